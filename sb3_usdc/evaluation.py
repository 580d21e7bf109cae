"""
Deprecated name of :mod:`sb3_usdc.metrics` (the Table I metrics, a library; ``python -m sb3_usdc.evaluate`` is the
command). Re-exports its public names and warns once on import; import from ``sb3_usdc.metrics`` instead.
"""

import warnings

from sb3_usdc.metrics import (
    EpisodeResult,
    aggregate_seeds,
    episode_outcome,
    format_table,
    table_rows,
    task_metrics,
    write_results,
)

warnings.warn(
    "sb3_usdc.evaluation is deprecated: import the Table I metrics from sb3_usdc.metrics", DeprecationWarning, stacklevel=2
)

__all__ = [
    "EpisodeResult",
    "aggregate_seeds",
    "episode_outcome",
    "format_table",
    "table_rows",
    "task_metrics",
    "write_results",
]
