"""The `hilobc` command line."""
def main() -> None:
    raise SystemExit("not yet")
