"""The Typer command line. The only place in anchortools that imports typer."""
