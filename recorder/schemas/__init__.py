"""protobuf schemas of the carpe engine messages (carpe_v1.proto) and their generated Python classes."""
