"""One module per fault kind (the context managers), and the shared block."""
