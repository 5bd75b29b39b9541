"""The car's agent: sources, front end, detection, messages, sinks."""
