"""Mission logs: MCAP recording, recovery, replay, re-run, ROS bag import, reports and the mission list.

One MCAP file per mission. Every Zenoh message is stored as it came (channel topic = the Zenoh key,
message encoding ``"sewerdrone"`` = the project's codec bytes, schema ``sewerdrone.<Type>`` = a JSON
schema generated from :mod:`sewerdrone.messages`), so replay republishes it bit-exact. Beside it, the
recorder writes Foxglove well-known messages (JSON) on ``foxglove/...`` topics, so the file also opens in
Foxglove and Rerun. Log time is the message's own capture stamp (epoch ns) where it has one.

Modules: :mod:`.schemas` (channel/schema mapping), :mod:`.writer` (synchronous MCAP writing),
:mod:`.recorder` (the threaded, crash-safe recorder), :mod:`.index` (the seek index, tails a growing
file), :mod:`.recover`, :mod:`.replay`, :mod:`.events`, :mod:`.rerun`, :mod:`.bag_import`,
:mod:`.report`, :mod:`.catalog`, :mod:`.synth` (synthetic missions for tests and benchmarks).
Nothing heavy (cv2, matplotlib, rosbags) is imported at package import.
"""
