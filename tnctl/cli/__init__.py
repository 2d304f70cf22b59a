"""The `tnctl` command line: one thin module per subcommand (parse options, call one library function,
write the outputs), the shared option groups in `tnctl.cli.options`, the entry point in `tnctl.cli.app`."""

from tnctl.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
