"""STL robustness, traffic rules and the rule hierarchy (plain PyTorch)."""
