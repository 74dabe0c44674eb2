"""Draw the seed paper's figures and its verdict table from a campaign directory.

    python docs/reproduction/figures.py docs/reproduction/paper

Pools the finished points (`jaxsed.campaign.collect`: results.json), then writes fig2_profiles,
fig3_interface, fig4_trends, fig5a_phi_r, fig8_friction, M_excess and domain_length (the same
point on several domain lengths, where the campaign has one) (PNG) and verdicts.md into the
directory (jaxsed/paper.py says what each claim checks).
"""

import argparse
from pathlib import Path

import jaxsed as js


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("campaign", type=Path, help="the campaign's --out directory")
    args = parser.parse_args()
    results = js.campaign.collect(args.campaign)
    for path in js.paper.draw_figures(args.campaign):
        print(path)
    table = args.campaign / "verdicts.md"
    table.write_text(js.paper.verdict_table(results))
    print(table)


if __name__ == "__main__":
    main()
