"""One module per task; each exposes `run(cfg, run_dir) -> dict`."""
