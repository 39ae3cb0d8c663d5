"""REST (and later gRPC) adapters over the pipeline; settings in one typed place."""
