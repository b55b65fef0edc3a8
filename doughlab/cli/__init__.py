"""The ``doughlab`` command line: wiring only; every command calls a library function."""
