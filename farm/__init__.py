"""legfarm's vocabulary: what every role shares (genomes, force curves, tasks, termination, the wire
protocol, the bus's keys, the config). It imports no other package of ours, and runs nothing."""
