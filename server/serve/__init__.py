"""Stage 3, serving: the weather service, viewers' connections, budgets, access, checkpoints and operations."""
