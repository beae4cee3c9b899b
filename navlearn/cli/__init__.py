"""The ``navlearn`` command line: parse the options, call one library function, print."""
