"""A module that fails when imported (a user constraint with a bug), for the CLI tests."""

raise RuntimeError("this module is broken on purpose")
