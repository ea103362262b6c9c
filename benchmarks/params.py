"""Parameter counts: PocketDP3 tiny / base, the reference network, LeRobot's DiffusionPolicy.

MetaWorld shapes: point cloud (512, 3), state (9,), action (4,); DiffusionPolicy sees a (3, 128, 128)
image + the 9-d state, with its defaults otherwise (ResNet-18 from random weights: nothing is downloaded).

    python -m benchmarks.params
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import (  # noqa: E402
    base_parser,
    count_params,
    diffusion_config,
    fmt,
    machine_info,
    md_table,
    pocketdp3_config,
    setup,
    write_results,
)


def _by_part(named: dict[str, int]) -> str:
    return ", ".join(f"{k} {v / 1e6:.3f}M" for k, v in named.items())


def main() -> None:
    args = base_parser(__doc__.splitlines()[0], quick=False).parse_args()
    setup(args)
    machine = machine_info(args.device)
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from benchmarks.reference_pocketdp3 import ReferencePocketDP3, spec_from_config
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy, count_parameters

    rows, data = [], {}
    for variant in ("tiny", "base"):
        policy = PocketDP3Policy(pocketdp3_config(variant))
        n = count_parameters(policy)
        parts = {
            "point encoder": count_params(policy.model.obs_encoder.pointcloud),
            "state encoder": count_params(policy.model.obs_encoder.state),
            "mixer": count_params(policy.model.denoiser),
        }
        data[f"pocketdp3_{variant}"] = {"params": n, "parts": parts}
        ref = ReferencePocketDP3(spec_from_config(policy.config))
        data[f"reference_{variant}"] = {"params": count_params(ref)}
        rows.append((f"PocketDP3-{variant} (ours)", n, parts))
        rows.append((f"Reference, hidden {policy.config.hidden_size}", count_params(ref), None))

    dp = DiffusionPolicy(diffusion_config())
    n_dp = count_params(dp)
    dp_parts = {
        "ResNet-18 image encoder": count_params(dp.diffusion.rgb_encoder),
        "1-D conv U-Net": count_params(dp.diffusion.unet),
    }
    cfg = dp.config
    dp_name = f"LeRobot DiffusionPolicy (ResNet-18, down_dims {list(cfg.down_dims)}, horizon {cfg.horizon})"
    data["diffusion_policy"] = {
        "params": n_dp,
        "parts": dp_parts,
        "config": {
            "down_dims": list(cfg.down_dims),
            "horizon": cfg.horizon,
            "n_obs_steps": cfg.n_obs_steps,
            "n_action_steps": cfg.n_action_steps,
            "vision_backbone": cfg.vision_backbone,
        },
    }
    rows.append((dp_name, n_dp, dp_parts))

    tiny = data["pocketdp3_tiny"]["params"]
    base = data["pocketdp3_base"]["params"]
    table = md_table(
        ["Model", "Parameters", "vs PocketDP3-tiny", "as % of DiffusionPolicy", "Parts"],
        [
            (name, fmt(n), f"{n / tiny:.2f}x", f"{100 * n / n_dp:.3f}%", _by_part(parts) if parts else "")
            for name, n, parts in rows
        ],
    )
    ratios = {
        "dp_over_tiny": n_dp / tiny,
        "dp_over_base": n_dp / base,
        "tiny_percent_of_dp": 100 * tiny / n_dp,
        "base_percent_of_dp": 100 * base / n_dp,
        "reference_equals_ours": all(
            data[f"reference_{v}"]["params"] == data[f"pocketdp3_{v}"]["params"] for v in ("tiny", "base")
        ),
    }
    data["ratios"] = ratios
    body = (
        table + "\n\n"
        f"DiffusionPolicy has {ratios['dp_over_tiny']:.0f}x the parameters of PocketDP3-tiny and "
        f"{ratios['dp_over_base']:.0f}x those of PocketDP3-base (tiny is {ratios['tiny_percent_of_dp']:.2f}% "
        f"of it, base {ratios['base_percent_of_dp']:.2f}%). Trainable parameters only; PocketDP3's EMA copy "
        "is not counted. The reference network has exactly our parameter count: "
        f"{ratios['reference_equals_ours']}."
    )
    write_results(args, "params", "Parameter counts (MetaWorld shapes)", body, data, machine, per_cpu_class=True)


if __name__ == "__main__":
    main()
