"""Other projects' dataset formats, read and written from the native one.

lerobot/: LeRobot v3.0 dataset folders (`anytraj export-lerobot`, `anytraj import-lerobot`).
libero.py: LIBERO's demonstration files as published (`anytraj import-libero`).
"""

from anytraj.interop.lerobot import ExportReport, ImportReport, VideoConfig, export_lerobot, import_lerobot

__all__ = ["ExportReport", "ImportReport", "VideoConfig", "export_lerobot", "import_lerobot"]
