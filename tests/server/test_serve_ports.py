"""`hilobc serve`'s port check: a listening port is taken, the port of a server that has just
stopped (its connections in TIME_WAIT) is not, so a restart right after Ctrl-C works."""

import socket

from hilobc.serve import _port_free


def _time_wait_port() -> int:
    """A port whose listener is closed and whose server side closed a connection first, so
    that connection sits in TIME_WAIT on this port, as after a server stops."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn's and viser's
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]
    cli = socket.create_connection(("127.0.0.1", port))
    conn, _ = srv.accept()
    conn.close()  # the server side closes first: TIME_WAIT is on its side, on this port
    cli.recv(1)
    cli.close()
    srv.close()
    return port


def test_a_listening_port_is_taken_and_a_just_stopped_one_is_free():
    with socket.socket() as ls:
        ls.bind(("127.0.0.1", 0))
        ls.listen()
        assert not _port_free("127.0.0.1", ls.getsockname()[1])
    port = _time_wait_port()
    # A plain bind() (no SO_REUSEADDR) fails here, which is what the check must not do.
    with socket.socket() as plain:
        try:
            plain.bind(("127.0.0.1", port))
            in_time_wait = False
        except OSError:
            in_time_wait = True
    assert in_time_wait, "the fixture did not leave the port in TIME_WAIT"
    assert _port_free("127.0.0.1", port)
