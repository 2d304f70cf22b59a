"""One module per `tnctl` subcommand; each exposes `register(subparsers)`."""
