"""Writing recordings: the protobuf schemas, the episode codec, the MCAP writer and its
writer process, the Recorder wrapper, and repacking.
"""
