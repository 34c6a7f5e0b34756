"""The zenoh mirror: a sans-I/O core (keys, streams, payloads, commands, the swarm's columnar sample, core) and the thin session shell around it (mirror, session options)."""
