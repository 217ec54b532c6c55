"""In-process experiment runners that reproduce the paper's table and figures."""
