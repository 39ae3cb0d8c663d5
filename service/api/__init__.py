"""The transports over the pipeline.

One application service (:mod:`.application`) with thin REST and gRPC adapters over it, and
the settings in one typed place (:mod:`.settings`).
"""
