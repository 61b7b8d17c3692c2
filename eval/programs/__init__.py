"""The top layer: the `psr` entry point (`cli`) and the programs that compose the others (`psr demo`,
`psr reproduce`), each running the real `psr` commands in this process.

Nothing below imports this package (tests/test_layering.py): the rest of `psr_eval` (simulation, offline
and closed-loop evaluation, reports) < `psr_train` < `psr_jax` < `openpi_bridge`.
"""
