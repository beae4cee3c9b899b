"""The shipped presets: run files without ``kind`` or ``[run]`` (``navlearn presets``)."""
