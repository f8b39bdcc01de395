"""Pictures of predictions and attention (matplotlib, Agg)."""
