"""Architecture numbers of BiDAStereo, with the released checkpoints' values as defaults.

The network code reads every width, window and iteration count from these frozen
dataclasses, so a narrower variant is a different config, not an edit of the network.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from .errors import InputError


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise InputError(f"invalid configuration: {message}")


@dataclass(frozen=True)
class EncoderConfig:
    """Residual feature encoder (spec sections 1 and 2)."""

    widths: tuple[int, int, int] = (64, 96, 128)  # stem/layer1, layer2, layer3 channels
    output_dim: int = 256


@dataclass(frozen=True)
class RAFTConfig:
    """The RAFT optical-flow network, "large" variant (spec section 1)."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    hidden_dim: int = 128  # GRU state channels (first part of the context encoder's output)
    context_dim: int = 128  # GRU input context channels (second part)
    corr_levels: int = 4
    corr_radius: int = 4
    motion_corr_dims: tuple[int, int] = (256, 192)  # convc1, convc2
    motion_flow_dims: tuple[int, int] = (128, 64)  # convf1, convf2
    head_dim: int = 256  # hidden width of the flow and mask heads
    motion_dim: int = 128  # motion features passed to the GRU, the 2 flow channels included
    upsample_rate: int = 8  # RAFT works at 1/8 resolution
    iters: int = 10

    def __post_init__(self) -> None:
        _require(self.hidden_dim + self.context_dim == self.encoder.output_dim,
                 "RAFT hidden_dim + context_dim must equal the context encoder's output_dim")


@dataclass(frozen=True)
class RefinementConfig:
    """The image-guided edge refinement after the last upsampling (not in the paper).

    A small 2D network that sees the left frame, the upsampled disparity and the photometric
    error of the right frame warped by it, and adds a residual to the disparity: its blocks run
    at ``1 / resolution`` of the frame, then a two-layer head at full resolution puts the edges
    where the full-resolution image has them (StereoNet's and HITNet's refinement stages).
    """

    channels: int = 16  # width of the blocks at 1 / resolution
    dilations: tuple[int, ...] = (1, 2, 4, 8, 1, 1)  # one dilated 3x3 residual block per entry
    head_channels: int = 8  # width of the full-resolution head's hidden layer
    resolution: int = 2  # the blocks run at 1 / resolution of the frame (1 or 2)
    disparity_scale: float = 32.0  # the disparity enters the network divided by this

    def __post_init__(self) -> None:
        _require(self.resolution in (1, 2), f"refinement resolution must be 1 or 2, got {self.resolution}")
        _require(self.channels >= 1 and self.head_channels >= 1, "refinement widths must be positive")
        _require(all(d >= 1 for d in self.dilations), f"refinement dilations must be >= 1, got {self.dilations}")
        _require(self.disparity_scale > 0, f"refinement disparity_scale must be > 0, got {self.disparity_scale}")


@dataclass(frozen=True)
class StereoConfig:
    """The stereo part: feature encoder, TFCL and the motion-propagation update module."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    hidden_dim: int = 128  # GRU state channels (first part of the left features)
    context_dim: int = 128  # context channels (second part of the left features)
    motion_state_dim: int = 48  # the motion hidden state M carried across iterations
    motion_dim: int = 128  # motion features passed to the GRU, the 2 flow channels included
    correlation_windows: tuple[tuple[int, int], tuple[int, int]] = ((1, 9), (3, 3))
    corr_group_dim: int = 96  # convc1, applied to each of the three correlation groups
    motion_corr_dim: int = 192  # convc2
    motion_flow_dims: tuple[int, int] = (128, 64)  # convf1, convf2
    gru_wide_kernel: int = 15  # first layer of the horizontal gates
    gru_kernel: int = 5  # every other GRU kernel, spatial and temporal
    head_dim: int = 256  # hidden width of the disparity and mask heads
    # Convex upsampling rate of every scale: the finest scale's reciprocal, which it follows from when
    # not given (None); saved configs hold the value, which must agree.
    upsample_rate: int | None = None
    # The cascade's resolutions, coarse to fine, as reciprocals of the frame size: the released
    # (16, 8, 4) refines at 1/16, 1/8 and 1/4; (16, 8) ends at 1/8 with 8x convex upsampling.
    scales: tuple[int, ...] = (16, 8, 4)
    # The disparity head's first 3x3x3 convolution as a 1x3x3 (space) then a 3x1x1 (time) one.
    factored_head: bool = False
    # The image-guided edge refinement of the final disparity; None (the paper's networks): none.
    refinement: RefinementConfig | None = None

    def __post_init__(self) -> None:
        _require(self.hidden_dim + self.context_dim == self.encoder.output_dim,
                 "stereo hidden_dim + context_dim must equal the feature encoder's output_dim")
        sizes = {h * w for h, w in self.correlation_windows}
        _require(len(sizes) == 1, "both correlation windows must have the same number of offsets")
        _require(len(self.scales) >= 1 and all(s in (4, 8, 16, 32) for s in self.scales)
                 and list(self.scales) == sorted(set(self.scales), reverse=True),
                 f"scales must be distinct values of 4, 8, 16, 32 from coarse to fine, got {self.scales}")
        if self.upsample_rate is None:
            object.__setattr__(self, "upsample_rate", self.scales[-1])
        _require(self.upsample_rate == self.scales[-1],
                 f"upsample_rate ({self.upsample_rate}) must equal the finest scale ({self.scales[-1]}): "
                 "the last convex upsampling reaches the full resolution")

    @property
    def corr_dim(self) -> int:
        """Channels of one local-correlation group: the window's size."""
        h, w = self.correlation_windows[0]
        return h * w


@dataclass(frozen=True)
class BiDAStereoConfig:
    """The whole model: RAFT on the right view plus the stereo network."""

    raft: RAFTConfig = field(default_factory=RAFTConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    # Not read by the model: a call's iterations are ``predict``/``stream``'s ``iters`` (else the
    # checkpoint's recommendation, else 20; bidastereo-compact recommends 6). Kept so that saved
    # configs (every trained checkpoint's holds it) still load: from_dict refuses missing keys.
    iters: int = 20
    pad_multiple: int = 32  # frames are padded to multiples of this
    min_padded_size: int = 128  # RAFT's 4-level pyramid needs padded sides of at least this

    @classmethod
    def compact(cls) -> BiDAStereoConfig:
        """The compact model trained by this library (``bidastereo-compact``, 1.74 M parameters).

        Narrower encoder, update module and heads than the released checkpoints, meant to run
        with a weight-free flow backend (DIS): it is trained with one, so no RAFT is shipped.
        Padded sides need only be multiples of 32 (no RAFT pyramid to feed).
        """
        encoder = EncoderConfig(widths=(32, 48, 64), output_dim=128)
        stereo = StereoConfig(
            encoder=encoder,
            hidden_dim=64,
            context_dim=64,
            motion_state_dim=24,
            motion_dim=64,
            corr_group_dim=48,
            motion_corr_dim=96,
            motion_flow_dims=(64, 32),
            head_dim=128,
        )
        return cls(stereo=stereo, iters=8, min_padded_size=32)

    @classmethod
    def fast(cls) -> BiDAStereoConfig:
        """A compact model at about a tenth of :meth:`compact`'s arithmetic per frame (0.54 M parameters).

        The paper's blocks all stay (TFCL, the motion-propagation update with its bidirectional
        alignment, the cascade), but the cascade ends at 1/8 with 8x convex upsampling, the
        horizontal gates' first kernel is 7 wide instead of 15, the disparity head is factored
        into space and time, and every width is narrower. Runs with a weight-free flow backend.
        """
        encoder = EncoderConfig(widths=(16, 32, 48), output_dim=64)
        stereo = StereoConfig(
            encoder=encoder,
            hidden_dim=32,
            context_dim=32,
            motion_state_dim=16,
            motion_dim=48,
            corr_group_dim=32,
            motion_corr_dim=64,
            motion_flow_dims=(32, 16),
            gru_wide_kernel=7,
            head_dim=64,
            scales=(16, 8),
            factored_head=True,
        )
        return cls(stereo=stereo, iters=8, min_padded_size=32)

    def with_refinement(self, refinement: RefinementConfig | None = None) -> BiDAStereoConfig:
        """This architecture with the image-guided edge refinement (default :class:`RefinementConfig`)."""
        return replace(self, stereo=replace(self.stereo, refinement=refinement or RefinementConfig()))

    def to_dict(self) -> dict:
        """Plain nested dict (JSON-serialisable) of every field; :meth:`from_dict` inverts it."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> BiDAStereoConfig:
        """Rebuild a config from :meth:`to_dict`'s output; unknown or missing keys are an error."""
        try:
            raft = dict(data["raft"])
            stereo = dict(data["stereo"])
            raft["encoder"] = EncoderConfig(**_tuples(raft["encoder"]))
            stereo["encoder"] = EncoderConfig(**_tuples(stereo["encoder"]))
            if stereo.get("refinement") is not None:  # configs saved before it existed have no key: none
                stereo["refinement"] = RefinementConfig(**_tuples(stereo["refinement"]))
            rest = {k: v for k, v in data.items() if k not in ("raft", "stereo")}
            return cls(raft=RAFTConfig(**_tuples(raft)), stereo=StereoConfig(**_tuples(stereo)), **rest)
        except (KeyError, TypeError) as error:
            raise InputError(f"invalid configuration: cannot rebuild BiDAStereoConfig from {data!r} ({error})") from None


def _tuples(fields: dict) -> dict:
    """JSON turns tuples into lists; config fields that are sequences are tuples (hashable, frozen)."""
    return {k: tuple(_tuples_deep(v)) if isinstance(v, list) else v for k, v in fields.items()}


def _tuples_deep(values: list) -> list:
    return [tuple(_tuples_deep(v)) if isinstance(v, list) else v for v in values]
