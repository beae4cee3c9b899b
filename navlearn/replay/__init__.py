"""Reading recordings: the episode reader, the column readers, rebuilding a Q-table from a
recording, and export to Arrow and Parquet.
"""
