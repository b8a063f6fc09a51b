"""Benchmarks and accuracy evaluation: scripts that print figures (never timed asserts).

Each ``bench_<area>.py`` exposes ``collect(quick: bool) -> list[Metric]`` and also runs on
its own (``.venv/bin/python -m appfusion.benchmarks.bench_<area>``). ``run_all`` gathers
them into one table for ``./appfusion bench``.
"""
