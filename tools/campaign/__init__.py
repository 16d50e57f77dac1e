"""Test campaigns: a scenario across a matrix of conditions, each case a deterministic lockstep
run in one process, scheduled on Dask (``opspace campaign``; docs/campaigns.md)."""
