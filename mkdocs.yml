# The documentation site: `make docs` builds it into site/ (offline, strict: a dead link fails the build,
# and `make test` builds it too).
site_name: anytraj
site_description: Any-point Trajectory Modeling as software - point tracks from action-free videos guide robot policies
docs_dir: docs
strict: true
theme:
  name: material
  font: false  # no web fonts: the site reads offline
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guide:
      - Collect and inspect data: guide/collect.md
      - Dataset format: guide/dataset-format.md
      - Point tracks: guide/tracks.md
      - Track transformer: guide/track-transformer.md
      - Track-guided policy: guide/policies.md
      - The benchmark: guide/benchmark.md
      - Serving a policy: guide/serving.md
      - Python API: guide/python-api.md
      - Ray: guide/ray.md
      - LeRobot datasets: guide/lerobot.md
  - Simulators:
      - Meta-World: simulators/metaworld.md
      - robosuite: simulators/robosuite.md
      - LIBERO: simulators/libero.md
  - Methods:
      - ATM and BC: methods/atm.md
      - VPT: methods/vpt.md
      - R3M-finetune: methods/r3m.md
      - Diffusion Policy and ATM-DP: methods/dp.md
      - UniPi and UniPi-Replan: methods/unipi.md
  - Experiments:
      - Cross-embodiment: experiments/cross-embodiment.md
  - Results:
      - Overview: results/index.md
      - mw10: results/mw10/README.md
      - mw10 report: results/mw10/report.md
      - mw10 track transformer: results/mw10/track_transformer.md
      - mw10 track transformer (MSE loss): results/mw10/track_transformer_mse.md
      - "Pilot: Diffusion Policy's encoder": results/pilots/dp_encoder/README.md
      - "Pilot: BC on PickPlaceCan": results/pilots/pickplace_bc/README.md
      - Cross-embodiment (Lift): results/cross_embodiment/README.md
      - Cross-embodiment report: results/cross_embodiment/report.md
      - Cross-embodiment attention: results/cross_embodiment/attention.md
      - Cross-embodiment held-out tracks: results/cross_embodiment/held_out_tracks_track_transformer.md
      - Held-out tracks, own videos: results/cross_embodiment/held_out_tracks_track_transformer_own_videos.md
      - Held-out tracks, other arm's videos: results/cross_embodiment/held_out_tracks_track_transformer_other_videos.md
      - Cross-embodiment, GripperOnly: results/cross_embodiment_gripper/README.md
      - GripperOnly report: results/cross_embodiment_gripper/report.md
      - GripperOnly attention: results/cross_embodiment_gripper/attention.md
  - Benchmarks:
      - Overview: benchmarks/index.md
      - Collection: benchmarks/collect.md
      - Tracking: benchmarks/tracking.md
      - Track transformer: benchmarks/track_transformer.md
      - Policy control step: benchmarks/policy.md
      - bf16 inference paths: benchmarks/bf16_paths.md
      - Training throughput: benchmarks/training.md
      - Serving: benchmarks/serving.md
      - UniPi: benchmarks/unipi.md
      - LIBERO env: benchmarks/libero_env.md
  - Development:
      - Architecture: development/architecture.md
      - Adding a policy: development/adding-a-policy.md
      - Adding a simulator: development/adding-a-simulator.md
      - Testing and numerics: development/testing.md
      - Reliability: development/reliability.md
      - Design notes: development/design.md
