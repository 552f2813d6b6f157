"""prhea's TensorBoard scalar events: the same events as tensorboardX writes, read back by its
protocol buffers with their checksums checked."""

import struct

import pytest

from prhea.events import ScalarWriter, crc32c


def test_crc32c_check_value():
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C catalogue's check value
    assert crc32c(b"") == 0


def read_events(path, event_class, reference_crc):
    """The Event protos of a TFRecord file, each record's two masked CRCs checked."""

    def masked(data):
        crc = reference_crc(data)
        return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF

    data, events, i = path.read_bytes(), [], 0
    while i < len(data):
        (length,) = struct.unpack("<Q", data[i : i + 8])
        assert struct.unpack("<I", data[i + 8 : i + 12])[0] == masked(data[i : i + 8])
        body = data[i + 12 : i + 12 + length]
        assert struct.unpack("<I", data[i + 12 + length : i + 16 + length])[0] == masked(body)
        event = event_class.FromString(body)
        assert event.wall_time > 0
        event.wall_time = 0
        events.append(event)
        i += 16 + length
    return events


@pytest.mark.parametrize("purge_step", [None, 1234])
def test_events_equal_tensorboardx(tmp_path, purge_step):
    tensorboardx = pytest.importorskip("tensorboardX")
    from tensorboardX.crc32c import crc32c as reference_crc
    from tensorboardX.proto.event_pb2 import Event

    scalars = [("train/score", 3.25, 1500), ("train/value_loss", 1e-3, 0), ("train/x", -7e5, 2**40)]
    ours = ScalarWriter(tmp_path / "ours", purge_step=purge_step)
    theirs = tensorboardx.SummaryWriter(str(tmp_path / "theirs"), purge_step=purge_step)
    for writer in (ours, theirs):
        for tag, value, step in scalars:
            writer.add_scalar(tag, value, step)
        writer.flush()
        writer.close()
    (path,) = (tmp_path / "ours").glob("events.out.tfevents.*")
    (reference,) = (tmp_path / "theirs").glob("events.out.tfevents.*")
    written = read_events(path, Event, reference_crc)
    assert written == read_events(reference, Event, reference_crc)
    assert [e.summary.value[0].tag for e in written if e.HasField("summary")] == [
        tag for tag, _, _ in scalars
    ]
