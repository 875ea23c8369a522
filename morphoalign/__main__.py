"""``python -m morphoalign``: the same command line as the ``morphoalign`` script."""

from morphoalign.cli import main

main()
