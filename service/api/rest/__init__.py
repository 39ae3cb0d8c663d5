"""The FastAPI application: schemas, routes, RFC 9457 problem responses."""
