"""The protobuf channels of ``flight.mcap`` (docs/LOGS.md): frames and MAVLink as raw bytes.

Two schemas, both stored in the file as a serialized ``FileDescriptorSet`` (MCAP schema
encoding ``protobuf``), which is what Foxglove, ``mcap cat --json`` and
``mcap_protobuf.decoder.DecoderFactory`` decode without any code of ours:

* ``foxglove.CompressedImage`` (PyPI ``foxglove-schemas-protobuf``) for ``/camera/image``:
  ``timestamp`` (google.protobuf.Timestamp, the exposure time in sim time), ``frame_id``
  "camera", ``data`` the JPEG bytes as the camera encoded them, ``format`` "jpeg".
* ``vtrack.MavlinkPacket`` for ``/mavlink/out`` and ``/mavlink/in``: ``msgid`` (int32; −1
  if the bytes are not a MAVLink frame), ``sysid``, ``compid`` (uint32, read from the
  header) and ``data``, the packet's bytes as sent.  There is no published protobuf type
  for a MAVLink frame, so this one is defined here, with the protobuf library's
  descriptor API (no generated code, no ``protoc``).

Functions: :func:`schema_data` (the bytes of a schema record), :func:`encode_image`,
:func:`encode_packet`; decoding is the reader's (``vtrack.logs.reader``), through
``mcap_protobuf``'s decoder factory from the schema in the file.
"""

from __future__ import annotations

from functools import lru_cache

__all__ = ["IMAGE", "PACKET", "schema_data", "encode_image", "encode_packet"]

IMAGE = "foxglove.CompressedImage"
PACKET = "vtrack.MavlinkPacket"


@lru_cache(maxsize=None)
def _packet_file():
    """The FileDescriptorProto of ``vtrack/mavlink_packet.proto`` (proto3)::

        package vtrack;
        message MavlinkPacket { int32 msgid = 1; uint32 sysid = 2; uint32 compid = 3;
                                bytes data = 4; }
    """
    from google.protobuf import descriptor_pb2 as d

    f = d.FileDescriptorProto(name="vtrack/mavlink_packet.proto", package="vtrack",
                              syntax="proto3")
    m = f.message_type.add(name="MavlinkPacket")
    F = d.FieldDescriptorProto
    for number, (name, kind) in enumerate((("msgid", F.TYPE_INT32), ("sysid", F.TYPE_UINT32),
                                           ("compid", F.TYPE_UINT32),
                                           ("data", F.TYPE_BYTES)), start=1):
        m.field.add(name=name, number=number, type=kind, label=F.LABEL_OPTIONAL, json_name=name)
    return f


@lru_cache(maxsize=None)
def _packet_class():
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    pool.Add(_packet_file())
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(PACKET))


@lru_cache(maxsize=None)
def _image_class():
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    return CompressedImage


@lru_cache(maxsize=None)
def schema_data(name: str) -> bytes:
    """The serialized FileDescriptorSet of schema ``name`` (its own file and what it imports)."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    if name == IMAGE:
        from mcap_protobuf.schema import build_file_descriptor_set

        return build_file_descriptor_set(_image_class()).SerializeToString()
    if name == PACKET:
        fds = FileDescriptorSet()
        fds.file.append(_packet_file())
        return fds.SerializeToString()
    raise KeyError(name)


def encode_image(t_s: float, jpeg: bytes, fmt: str = "jpeg", frame_id: str = "camera") -> bytes:
    """A ``foxglove.CompressedImage`` message; ``t_s`` (s) → timestamp {seconds, nanos}."""
    sec = int(t_s)
    m = _image_class()(frame_id=frame_id, data=jpeg, format=fmt)
    m.timestamp.seconds = sec
    m.timestamp.nanos = min(999_999_999, max(0, int(round((t_s - sec) * 1e9))))
    return m.SerializeToString()


def encode_packet(msgid: int, sysid: int, compid: int, data: bytes) -> bytes:
    """A ``vtrack.MavlinkPacket`` message."""
    return _packet_class()(msgid=msgid, sysid=sysid, compid=compid, data=data).SerializeToString()
