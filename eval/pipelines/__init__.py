"""Dataset-level pipelines the CLI commands call (reading stores, fitting, writing results)."""
