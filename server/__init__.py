"""Server: composes sim, storage and trainer; the FastAPI app, live loop and the `hilobc` CLI."""
