"""The demonstration studio: viser scene of a task, per-client sessions, recorder, playback.

`server.StudioServer` runs the embedded viser server and the session registry; the FastAPI
routes in `backend.api.routes.studio_sockets` relay viser's websocket and the keypoint stream to
it, and `backend.api.routes.studio` serves the sessions' REST API.
"""
