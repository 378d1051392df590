"""The dashboard's refusal of viser's share tunnel (a public URL to the dashboard that viser
opens for any browser's Share button, without a check), installed at start and verified: a
viser whose hook moved stops the dashboard from starting instead of leaving the tunnel open."""

from __future__ import annotations


def refuse_share_tunnel(srv, messages, error: type[Exception]) -> None:
    """Unregister viser's ShareUrlRequest handler (it opens a public tunnel for any client) and
    disable ``request_share_url``. When viser no longer has that hook where we look for it (a
    rename in a new release), the refusal cannot be installed: the dashboard does not start,
    rather than start with a Share button that would work."""
    ws = getattr(srv, "_websock_server", None)
    handlers = getattr(ws, "_incoming_handlers", None)
    msg = getattr(messages, "ShareUrlRequest", None)
    unregister = getattr(ws, "unregister_handler", None)
    if msg is None or not isinstance(handlers, dict) or msg not in handlers or unregister is None:
        srv.stop()
        raise error(
            "cannot refuse viser's share tunnel: its ShareUrlRequest handler is not where this "
            f"panel looks for it (viser {_viser_version()} changed?); not starting a dashboard "
            "whose Share button could open a public tunnel"
        )
    unregister(msg)
    if msg in handlers:  # pragma: no cover  (unregister_handler changed its meaning)
        srv.stop()
        raise error("viser kept its ShareUrlRequest handler after unregister_handler")
    srv.request_share_url = lambda *a, **k: None


def _viser_version() -> str:
    import viser

    return getattr(viser, "__version__", "?")
