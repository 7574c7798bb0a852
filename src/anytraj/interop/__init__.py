"""Other projects' dataset formats, read and written from the native one.

lerobot.py: LeRobot v3.0 dataset folders (`anytraj export-lerobot`, `anytraj import-lerobot`).
"""

from anytraj.interop.lerobot import ExportReport, ImportReport, VideoConfig, export_lerobot, import_lerobot

__all__ = ["ExportReport", "ImportReport", "VideoConfig", "export_lerobot", "import_lerobot"]
