"""experiments: one script per paper table, their statistics and table writers, and the `paco` CLI.

Each table script prints its table and writes CSV, Markdown and LaTeX to `experiments/results/` (or
`--out`), recording the seed and the git revision.
"""
