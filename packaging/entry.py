"""Entry point of the PyInstaller build (packaging/build.sh): the ``intus`` command line.

``freeze_support`` lets the frozen executable serve as its own multiprocessing children
(``intus batch`` starts its Dask workers that way; the Anny cache build runs in a child too).
"""
import multiprocessing
import sys

if __name__ == "__main__":
    multiprocessing.freeze_support()
    from intus.app.cli import main

    if len(sys.argv) == 1:  # started from the desktop entry without arguments: the workbench
        sys.argv.append("gui")
    sys.exit(main())
