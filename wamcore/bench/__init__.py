"""Inference benchmarks: per-stage latency, peak memory and roofline of one action chunk."""

from wamcore.bench.latency import LatencyBenchSpec, render_markdown, run_latency, write_result

__all__ = ["LatencyBenchSpec", "render_markdown", "run_latency", "write_result"]
