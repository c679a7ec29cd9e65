"""The ``farm`` command and the runs it starts: the one place that wires the roles together
(docs/architecture.md)."""
