"""The live API's routers, one module per resource (session and control, recorded data,
training); :func:`server.app.create_app` includes them."""
