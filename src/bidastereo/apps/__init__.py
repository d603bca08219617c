"""The applications on top of the library: prediction jobs and their output folders, live capture,
runs on a Ray cluster, and the ``bidastereo`` command line.

It may import every other layer; nothing in the package imports it (except ``__main__``).
"""
