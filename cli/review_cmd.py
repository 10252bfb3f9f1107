"""`physlabel review WS`: the review pages (served locally, or exported as files)."""
from __future__ import annotations

import click

from physlabel.workspace import Workspace


@click.command("review")
@click.argument("ws", type=click.Path(file_okay=False))
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on, IPv4 or IPv6 (loopback by default: the page writes to the workspace).")
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="Port to listen on (0 = any free port).")
@click.option("--reviewer", default=None, help="Name stored with your corrections (the page can change it).")
@click.option("--export", "export_dir", type=click.Path(file_okay=False), default=None,
              help="Write the pages as files to this folder (read-only, open without a server) and exit.")
def review(ws, host, port, reviewer, export_dir):
    """Look at and fix the labels: a queue of parts ordered by doubt, an object page with
    every view, outlines coloured by material and each part's provenance, keyboard
    corrections (written as human labels that rasterize prefers), and a summary with plots.
    docs/review.md
    """
    workspace = Workspace.open(ws)
    if export_dir:
        from physlabel.review.export import export

        counts = export(workspace, export_dir)
        click.echo(f"exported {counts['objects']} objects ({counts['views']} views, {counts['panels']} part images) "
                   f"to {export_dir}/index.html")
        return
    from physlabel.review.server import make_server

    server = make_server(workspace, host, port, reviewer)
    if host not in ("127.0.0.1", "localhost", "::1"):
        click.echo(f"warning: listening on {host}: anyone who can reach it can change this workspace's labels", err=True)
    click.echo(f"review {ws}: {server.url}  (Ctrl-C stops; each correction takes the workspace lock briefly)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        click.echo("stopped")
    finally:
        server.server_close()
