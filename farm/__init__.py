"""legfarm: what coordinator and worker share (genomes, tasks, wire formats, config, CLI)."""
