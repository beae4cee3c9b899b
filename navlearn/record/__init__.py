"""Writing recordings: the protobuf schemas, the decisions' codecs (``decision_codec``,
``pbcolumns``), the episode file and mcap's writer under it (``episode_file``,
``mcap_writer``), its writer process, the Recorder wrapper, and repacking.
"""
