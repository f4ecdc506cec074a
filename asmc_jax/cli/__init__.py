"""The ``asmc`` command line."""
