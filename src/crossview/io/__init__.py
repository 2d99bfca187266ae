"""File formats, one module each. Every writer goes through `atomic` so an
interrupted run never leaves a truncated file under its final name."""
