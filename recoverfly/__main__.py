"""`python -m recoverfly ...` is the `recoverfly` command."""

from recoverfly.cli import main

main()
