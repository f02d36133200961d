"""One module per ``citrusmap`` subcommand (see :mod:`pipeline.cli`)."""
