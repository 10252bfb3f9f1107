"""`physlabel materials`: print the material table with derived elastic constants."""
from __future__ import annotations

import json

import click

from physlabel.material_table import load_table
from physlabel.physics import part_physics


@click.command("materials")
@click.option("--table", "table_path", type=click.Path(dir_okay=False), default=None,
              help="A user material table (TOML) that replaces or extends the bundled one.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def materials(table_path: str | None, as_json: bool) -> None:
    """Show the material vocabulary: ranges, sources and the values painted at typical Shore."""
    table = load_table(table_path)
    rows = []
    for m in table:
        p = part_physics(m)
        rows.append({
            "id": m.id, "name": m.name, "e_from": m.e_from,
            "density": vars(m.density), "youngs_modulus": vars(m.youngs_modulus),
            "poisson": vars(m.poisson), "friction": vars(m.friction), "shore": vars(m.shore),
            "typical": {k: v for k, v in vars(p).items() if k not in ("material", "material_id")},
        })
    if as_json:
        click.echo(json.dumps({"materials": rows, "sources": table.sources}, indent=2))
        return
    head = f"{'id':>2} {'material':<9} {'rho kg/m3':>9} {'E Pa':>9} {'nu':>5} {'mu_k':>5} {'Shore':>10} {'E from':>6} {'K Pa':>9} {'G Pa':>9}"
    click.echo(head)
    for m, r in zip(table, rows):
        t = r["typical"]
        shore = f"{m.shore.scale}{m.shore.min:g}-{m.shore.max:g}"
        click.echo(f"{m.id:>2} {m.name:<9} {t['density']:>9.0f} {t['youngs_modulus']:>9.2e} {t['poisson']:>5.2f} "
                   f"{t['friction']:>5.2f} {shore:>10} {m.e_from:>6} {t['bulk_modulus']:>9.2e} {t['shear_modulus']:>9.2e}")
