"""The coordinator: the optimisers (pure ask/tell objects) and the coordinator role that serves them to
workers over the bus."""
