"""The coordinator: the evolution engine and the farm around it."""
