"""gRPC adapter: the Relocalizer service, health and reflection (package reloc.v1)."""
