"""Stage 4, fan-out: the origin's frames published to NATS JetStream, and relays that serve them on."""
