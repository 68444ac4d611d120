"""
The command line: :mod:`~rosmotor.cli.main` and one module per command.
"""
