"""The zenoh mirror: keys, payloads and commands, and the thin session shell around them."""
