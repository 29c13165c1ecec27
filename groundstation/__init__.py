"""The operator's ground station, in the browser.

Parts:

- :mod:`groundstation.settings` — :class:`GroundStationSettings` (host, port, tokens, link, log dir,
  drones served, CORS origins), validated; weak or placeholder tokens are refused.
- :mod:`groundstation.state` — :class:`GroundStationState`: the newest data of every drone, fed by
  ``link.subscribe("sewerdrone/*/**")`` and liveliness ``sewerdrone/*/alive/**``; frames are
  undistorted and JPEG-encoded on one processing thread (newest wins) and pushed to per-browser
  :class:`LiveFeed` slots. It holds ``sewerdrone/<id>/alive/groundstation`` for each drone served.
  Its parts: :mod:`groundstation.wire` (JSON and frame messages), :mod:`groundstation.frames`
  (undistortion and encoding), :mod:`groundstation.snapshot` (a drone's state as the page shows it).
- :mod:`groundstation.api.app` — ``create_app(settings, *, link=None, replay=None) -> FastAPI``.
- :mod:`groundstation.scene3d` — the viser 3D scene, relayed on the page's port.
- :mod:`groundstation.replay_api` — the :class:`ReplayControl` protocol a log replay implements.
- :mod:`groundstation.server` — :class:`GroundStationServer` (background thread) and ``run_server``.
- ``groundstation/ui/`` — the page (plain HTML/JS/CSS).
- :mod:`evaluation.bench_latency` — ``sewerdrone bench latency``.

Run it: ``sewerdrone groundstation --port 8080`` prints ``http://127.0.0.1:8080/?token=...``; open
that link (it sets an HttpOnly cookie and drops the token from the address bar). Keys on the page:
H = HOLD, A or Esc = ABORT. API docs at ``/docs`` (the OpenAPI schema at ``/openapi.json``).
"""
