"""The paper's experiments on synthetic domain pairs: plan, run, tables, figures, report.

``make benchmark`` (``adaptlps-benchmark run``) generates the synthetic worlds, preprocesses every
pair, trains and evaluates every method and ablation of the plan set in pipelines.toml
(``[benchmark]``), and writes reports/benchmark.md with its figures.
"""
