"""The Python implementations of the compiled core's equations: test oracles only."""
