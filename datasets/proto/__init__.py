"""Versioned protobuf schemas of the session log (.proto sources and generated modules)."""
