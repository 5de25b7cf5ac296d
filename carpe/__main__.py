"""`python -m carpe`: the `carpe` command."""

from carpe.cli import main

main()
