"""``python -m piezoctl``."""

from piezoctl.cli import main

main()
