"""One module per `exo` sub-command family; each exposes `register(subparsers)`.

Command modules import heavy dependencies (torch, models) inside their handlers, so that
`exo --help` and light commands start fast.
"""
