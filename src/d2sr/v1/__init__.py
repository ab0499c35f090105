"""Generated wire code for the d2sr.v1 protobuf package (tools/gen_proto.py). Never edit."""
