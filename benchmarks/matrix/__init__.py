"""The paper matrix's parts, one module per concern; ``benchmarks/paper_matrix.py`` is its command line."""
