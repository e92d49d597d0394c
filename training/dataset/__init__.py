"""The Nash data set: its on-disk format, the solves that fill it, value gradients, visited-state sets, aggregation."""
