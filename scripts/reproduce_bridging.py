"""Thin entry point: the same as ``python -m lfd_torch.experiments`` (see its ``--help``)."""

from lfd_torch.experiments.__main__ import main

if __name__ == "__main__":
    raise SystemExit(main())
