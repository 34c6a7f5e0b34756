"""MAVLink: the sans-I/O node and one module per microservice, the UDP links (the only sockets), telemetry encoders and stream scheduling, the tlog."""
