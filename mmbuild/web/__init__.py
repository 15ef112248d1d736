"""Files the report ships beside its page (the model explorer)."""
