"""The `ofa` command line: launcher, tasks, viewer, benchmarks."""
