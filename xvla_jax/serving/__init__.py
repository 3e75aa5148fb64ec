"""Serving: the X-VLA `POST /act` HTTP protocol (server), its json-numpy wire format, and a light client.

Import the submodules directly; this package imports nothing so that `serving.client` stays light
(numpy + stdlib) and `serving.json_numpy` does not pull in jax or fastapi.
"""
