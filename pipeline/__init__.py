"""The CAESAR method and its data plumbing, importable without Ray or HTTP."""
