"""``python -m macif``: the ``macif`` command (:func:`macif.cli.console_main`), for environments
where the console script is not on the PATH."""

from macif.cli import console_main

if __name__ == "__main__":
    console_main()
