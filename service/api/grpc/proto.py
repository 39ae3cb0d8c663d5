"""The gRPC contract in Python, for clients and the server alike.

``pb`` holds the ``reloc.v1`` messages, ``pb_grpc`` the ``Relocalizer`` stub and servicer.
Generated from ``proto/reloc/v1/relocalizer.proto`` by ``make proto`` into ``_generated/``
(private: its layout is protoc's); import them from here.
"""

from service.api.grpc._generated.reloc.v1 import relocalizer_pb2 as pb
from service.api.grpc._generated.reloc.v1 import relocalizer_pb2_grpc as pb_grpc

__all__ = ["pb", "pb_grpc"]
