"""Reading recordings: the MCAP record layout (``layout``, shared with the writer), the
recorded episode (``episode``), the streaming walker (``walk``), the episode reader
(``reader``), the column readers (``columns``, ``indexed``, on the protobuf ``wire``),
rebuilding a Q-table from a recording, and export to Arrow and Parquet.
"""
