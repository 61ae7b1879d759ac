"""The ``kittishape`` command line (click)."""
