"""Every width and count of the network, in one object (saved inside the weights file)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace


@dataclass(frozen=True)
class ModelConfig:
    """Architecture hyper-parameters. ``paper`` follows the paper; ``cpu`` reduces widths only."""

    n_points: int = 2048  # input points N (resolutions N, N/2, N/4)
    n_resolutions: int = 3
    tnet_widths: tuple[int, ...] = (64, 128, 256)  # alignment T-Net point MLP
    tnet_fc: tuple[int, ...] = (128, 64)  # FC widths of the feature T-Nets (and alignment's)
    enc_widths1: tuple[int, ...] = (64, 128)  # encoder MLP before the feature T-Net
    ftnet_widths: tuple[int, ...] = (64, 128, 256)
    enc_widths2: tuple[int, ...] = (256, 512)  # after [point feature, global feature]
    code_dim: int = 512  # S_final after reducing the concatenated per-resolution codes
    gru_layers: int = 2
    dec_widths: tuple[int, ...] = (512, 1024)
    n_control: int = 256  # control points from P_align⁰ (GCC)
    n_coarse: int = 1792  # P_r points; P_in = n_control + n_coarse
    window: int = 3  # sliding window of aligned frames (current + 2 past)
    ball_radius: float = 0.06  # normalised units (the car diagonal is 1)
    ball_k: int = 16
    n_fe: int = 1024  # distinct (FPS) points per aligned frame that FE groups
    fe_widths: tuple[int, ...] = (32, 64)  # FE: grouped points → feature
    refine_widths: tuple[int, ...] = (128, 64)  # MLP on [FE(current), FE(past), xyz, flag]
    se_reduction: int = 4
    graph_k: int = 8
    gcn_widths: tuple[int, ...] = (64, 64, 64)
    max_offset: float = 0.05  # GCN displacement bound (normalised units)
    align_fc: tuple[int, ...] | None = None  # the alignment T-Nets' FC widths (None: tnet_fc)
    box_input: bool = False  # the tracker box's l, w, h / diagonal join the shape code
    extra: dict = field(default_factory=dict)

    @property
    def n_out(self) -> int:
        return self.n_control + self.n_coarse

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()
                 if k in cls.__dataclass_fields__}
        return cls(**known)


PRESETS = {
    # the paper's sizes (shape code as large as its 1024-d PCN-style encoder)
    "paper": ModelConfig(enc_widths2=(512, 1024), code_dim=1024, dec_widths=(1024, 1024),
                         tnet_widths=(64, 128, 1024), tnet_fc=(512, 256),
                         ftnet_widths=(64, 128, 1024)),
    # trained on the 2-core CPU: same architecture, narrower layers
    "cpu": ModelConfig(tnet_widths=(32, 64, 128), tnet_fc=(64, 32), enc_widths1=(32, 64),
                       ftnet_widths=(32, 64, 128), enc_widths2=(128, 256), code_dim=256,
                       dec_widths=(256, 512), fe_widths=(32, 48), refine_widths=(64, 48),
                       gcn_widths=(48, 48, 48), n_fe=512, ball_k=8, ball_radius=0.08),
    # unit tests
    "tiny": ModelConfig(n_points=128, tnet_widths=(8, 16), tnet_fc=(16,), enc_widths1=(8, 16),
                        ftnet_widths=(8, 16), enc_widths2=(16, 32), code_dim=32,
                        dec_widths=(32,), n_control=16, n_coarse=112, ball_k=4, n_fe=64,
                        fe_widths=(8,), refine_widths=(16,), graph_k=4, gcn_widths=(16, 16)),
}
# the cpu widths on 512 input points, reading the tracker box's l, w, h (the shipped v2 weights)
PRESETS["cpu512"] = replace(PRESETS["cpu"], n_points=512, n_fe=256, box_input=True)
