"""Stateless workers: take a task and a genome from the bus, simulate, reply."""
