"""Sub-commands of `lsm`; see app/cli.py."""
