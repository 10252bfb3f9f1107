"""`physlabel materials`: print the material table with derived elastic constants."""
from __future__ import annotations

import json

import click

from physlabel.material_table import load_table
from physlabel.physics import YOUNGS_MODES, part_physics

from physlabel.cli.common import json_option


@click.command("materials")
@click.option("--table", "table_path", type=click.Path(dir_okay=False), default=None,
              help="A user material table (TOML) that replaces or extends the bundled one.")
@json_option()
def materials(table_path: str | None, as_json: bool) -> None:
    """Show the material vocabulary: ranges, sources and the values painted at typical Shore.

    E is shown both ways `rasterize --youngs` derives it: `report` (default: Shore -> E
    clipped to the material's range, every material) and `table` (the table's e_from per
    material: its typical E where e_from = "table"); K and G are the report's.
    """
    table = load_table(table_path)
    rows = []
    for m in table:
        by_mode = {mode: part_physics(m, youngs=mode) for mode in YOUNGS_MODES}
        rows.append({
            "id": m.id, "name": m.name, "e_from": m.e_from,
            "density": vars(m.density), "youngs_modulus": vars(m.youngs_modulus),
            "poisson": vars(m.poisson), "friction": vars(m.friction), "shore": vars(m.shore),
            "typical": _values(by_mode["report"]),
            "typical_youngs_table": _values(by_mode["table"]),
        })
    if as_json:
        click.echo(json.dumps({"materials": rows, "sources": table.sources,
                               "typical": "values at the typical Shore reading, E by `rasterize --youngs report` (default)",
                               "typical_youngs_table": "the same with `rasterize --youngs table`"}, indent=2))
        return
    head = (f"{'id':>2} {'material':<9} {'rho kg/m3':>9} {'nu':>5} {'mu_k':>5} {'Shore':>10} "
            f"{'E report':>9} {'E table':>9} {'e_from':>6} {'K Pa':>9} {'G Pa':>9}")
    click.echo(head)
    for m, r in zip(table, rows):
        t, legacy = r["typical"], r["typical_youngs_table"]
        shore = f"{m.shore.scale}{m.shore.min:g}-{m.shore.max:g}"
        click.echo(f"{m.id:>2} {m.name:<9} {t['density']:>9.0f} {t['poisson']:>5.2f} {t['friction']:>5.2f} {shore:>10} "
                   f"{t['youngs_modulus']:>9.2e} {legacy['youngs_modulus']:>9.2e} {m.e_from:>6} "
                   f"{t['bulk_modulus']:>9.2e} {t['shear_modulus']:>9.2e}")
    click.echo("E report: Shore -> E clipped to the material's E range (rasterize default); "
               "E table: `rasterize --youngs table` (typical E where e_from = table).")


def _values(p) -> dict:
    return {k: v for k, v in vars(p).items() if k not in ("material", "material_id")}
