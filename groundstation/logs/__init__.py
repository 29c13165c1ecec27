"""Mission logs: MCAP recording, recovery, replay, re-run, ROS bag import, reports and the mission list.

One MCAP file per mission, written and read through the ``mcap`` library. Every camera frame is stored
once, binary, as the Foxglove protobuf message that shows it (``foxglove.CompressedImage`` for the
tracking camera, ``foxglove.RawImage`` 16UC1 millimetres for depth) on the Zenoh key's topic; every
other Zenoh message as it came (channel topic = the Zenoh key, message encoding ``"sewerdrone"`` = the
project's codec bytes, schema ``sewerdrone.<Type>`` = a JSON schema generated from
:mod:`sewerdrone.messages`), with a Foxglove JSON view beside it on ``foxglove/...`` topics. Replay
rebuilds the frames' messages exactly (:func:`.schemas.image_from_record`), so it republishes what
came. Log time is the message's own capture stamp (epoch ns) where it has one.

Modules: :mod:`.schemas` (channel/schema mapping, the frame records), :mod:`.writer` (synchronous
MCAP writing), :mod:`.recorder` (the threaded, crash-safe recorder), :mod:`.index` (the seek index,
tails a growing file), :mod:`.recover`, :mod:`.replay`, :mod:`.events`, :mod:`.rerun`,
:mod:`.bag_import`, :mod:`.report`, :mod:`.catalog`. Nothing heavy (cv2, matplotlib, rosbags,
protobuf) is imported at package import.
"""
