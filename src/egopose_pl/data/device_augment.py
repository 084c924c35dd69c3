"""The device half of `augment_on: device` (data/datamodule.py): what the loader workers leave out, applied batched
on the batch's device by the stages' on_after_batch_transfer.

The workers make every draw of the host path (the same seeds, the same order) and the cheap numpy updates of
camera, 2D and 3D from it, but neither warp the image nor change its pixels nor render heatmaps: a batch holds
each image as decoded (resized to the model input when stored at another size), and
  warp           (B, [V,] 2, 3) float32: the affine taking those pixels to the augmented image's (the geometric
                 draw: zoom as a focal change and rotation about the principal point, flip; every step of the
                 lens-consistent augmentation is affine in pixels, augment.py)
  photometric    (B, [V,] DEVICE_PARAMS) float32: the photometric draw (augment.DEVICE_SLOTS)
  heatmap_sigma  (B,) float32 heatmap px; no `heatmaps` and `joint_weight`
  noise_seed     int: the seed of the batch's noise field (a function of its draws)
  jpeg           with `decode_on: device` only: per image (the (B, V) slots flattened) (shard, JPEG bytes) of an
                 image the workers left undecoded, or None for one they decoded; those slots hold no pixels yet
`finish_batch` first decodes such JPEGs into their slots with torchvision.io.decode_jpeg on the batch's device
(nvjpeg on a GPU, libjpeg-turbo on the CPU: OpenCV's pixels there); one that does not decode is a SampleError
naming its shard and key (the workers skip a bad sample; here the batch is already made).
`finish_batch` turns such a batch into the host path's: one bilinear grid_sample per image (zero outside, as
cv2.warpAffine's constant border), the photometric parts on float tensors (tone, tint, noise, blur; JPEG
re-compression is skipped), the black area re-applied, the image rounded back to uint8, and the heatmap
targets rendered from the final 2D (heatmaps.encode). Labels and cameras equal the host path's; images differ by
interpolation and rounding (tests/unit/test_device_augment.py states the tolerance) and the noise by its
realisation (its strength and structure are the host's: half-resolution Gaussian noise upsampled bilinearly).
No host-device synchronisation.
"""

from __future__ import annotations

from typing import Any, NoReturn

import torch
import torch.nn.functional as F
from torchvision.io import ImageReadMode, decode_jpeg

from .augment import DEVICE_SLOTS, KEEP_BLACK_SLOT
from .heatmaps import HeatmapCodec
from .sample import SampleError

DEVICE_FIELDS = ("warp", "photometric", "heatmap_sigma", "noise_seed", "jpeg")  # dropped by finish_batch
BLACK_LEVEL = 3.5  # a warped pixel whose every channel is below this is black (uint8 <= 3, as the host's mask)
BLUR_RADIUS = 2  # taps each side: kernel 3 or 5 (augment.Photometric._draw_blur)


def warp_images(image: torch.Tensor, warp: torch.Tensor) -> torch.Tensor:
    """image (N, 3, S, S) float, warp (N, 2, 3) pixel affines source -> output -> (N, 3, S, S): each output pixel
    bilinear at its source position, zero outside the source (one grid_sample)."""
    n, size = len(image), image.shape[-1]
    (a, b), (c, d) = warp[:, 0, :2].unbind(-1), warp[:, 1, :2].unbind(-1)
    inverse = torch.stack([d, -b, -c, a], -1).reshape(n, 2, 2) / (a * d - b * c).reshape(n, 1, 1)
    # output -> source in grid_sample's coordinates (align_corners=False): pixel p = (size n + size - 1) / 2
    centre = (size - 1) / 2
    shift = (inverse @ (centre - warp[:, :, 2:]) - centre) / (size / 2)
    grid = F.affine_grid(torch.cat([inverse, shift], 2), list(image.shape), align_corners=False)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def blur_images(image: torch.Tensor, kernel: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """image (N, C, S, S), per image the Gaussian kernel size (N,) (3 or 5; 0 or 1: unchanged) and sigma (N,) px ->
    blurred (cv2.GaussianBlur's kernel and its reflect-101 border), one grouped convolution per axis."""
    n, c = image.shape[:2]
    offsets = torch.arange(-BLUR_RADIUS, BLUR_RADIUS + 1, dtype=image.dtype, device=image.device)
    taps = torch.exp(-offsets ** 2 / (2 * sigma.clamp_min(1e-3)[:, None] ** 2))
    taps = taps * (offsets.abs() <= (kernel.clamp_min(1)[:, None] - 1) / 2)
    taps = (taps / taps.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (N C, 5), one kernel per channel
    flat = F.pad(image.reshape(1, n * c, *image.shape[2:]), (BLUR_RADIUS,) * 4, mode="reflect")
    flat = F.conv2d(flat, taps[:, None, :, None], groups=n * c)
    flat = F.conv2d(flat, taps[:, None, None, :], groups=n * c)
    return flat.reshape(image.shape)


def photometric_images(image: torch.Tensor, params: torch.Tensor, noise_seed: int) -> torch.Tensor:
    """image (N, 3, S, S) float grey levels 0..255 (warped), params (N, DEVICE_PARAMS) -> the photometric parts in
    the host's order (tone, tint, noise, blur), clipped to 0..255 after each, then the black area (pixels black
    before) re-applied where KEEP_BLACK_SLOT is set. The noise field comes from a Generator seeded by noise_seed."""
    n, size = len(image), image.shape[-1]

    def column(name: str) -> torch.Tensor:
        return params[:, DEVICE_SLOTS[name]].reshape(n, -1, 1, 1)

    black = (image < BLACK_LEVEL).all(1, keepdim=True) & (params[:, KEEP_BLACK_SLOT] > 0).reshape(n, 1, 1, 1)
    tone = column("tone")
    image = (tone[:, :1] * 255.0 * (image / 255.0) ** tone[:, 1:]).clamp(0, 255)
    image = torch.einsum("nij,njhw->nihw", params[:, DEVICE_SLOTS["tint"]].reshape(n, 3, 3), image).clamp(0, 255)
    half = size // 2 + 2  # upsampled x2 and cropped: noise drawn at half resolution, as the host's noise bank
    generator = torch.Generator(image.device).manual_seed(noise_seed)
    noise = torch.randn((n, 3, half, half), generator=generator, device=image.device, dtype=image.dtype)
    noise = F.interpolate(noise, scale_factor=2.0, mode="bilinear", align_corners=False)[..., 1:size + 1, 1:size + 1]
    image = (image + column("noise")[:, :1] * noise).clamp(0, 255)
    blur = params[:, DEVICE_SLOTS["blur"]]
    image = blur_images(image, blur[:, 0], blur[:, 1])
    return image.masked_fill(black, 0.0)


def decode_jpegs(image: torch.Tensor, jpeg: list[tuple[str, bytes] | None], keys: list[str]) -> torch.Tensor:
    """image (B, [V,] 3, S, S) uint8 on its device, jpeg: per image slot (shard, bytes) or None (module docstring),
    keys: the B sample keys -> `image` with those slots decoded on its device (written in place). SampleError
    (shard, key) for a JPEG that does not decode or is not S x S."""
    todo = [i for i, entry in enumerate(jpeg) if entry is not None]
    if not todo:
        return image
    flat, size = image.flatten(0, -4), image.shape[-1]
    data = [torch.frombuffer(bytearray(jpeg[i][1]), dtype=torch.uint8) for i in todo]  # writable copies
    per_row = len(jpeg) // len(keys)

    def fail(i: int, reason: str) -> NoReturn:
        raise SampleError(jpeg[i][0], keys[i // per_row], f"jpg {reason}")

    try:
        decoded = decode_jpeg(data, mode=ImageReadMode.RGB, device=image.device)
    except RuntimeError:  # which one: decoded one at a time
        for i, one in zip(todo, data):
            try:
                decode_jpeg(one, mode=ImageReadMode.RGB, device=image.device)
            except RuntimeError as e:
                fail(i, f"does not decode on the device: {str(e).splitlines()[0]}")
        raise
    for i, picture in zip(todo, decoded):
        if picture.shape != (3, size, size):
            fail(i, f"decodes to {tuple(picture.shape)} on the device, not (3, {size}, {size})")
    flat[todo] = torch.stack(decoded)
    return image


def finish_batch(batch: dict[str, Any], codec: HeatmapCodec) -> dict[str, Any]:
    """A batch of the device path (module docstring) -> the host path's batch, on the batch's device: `image`
    (B, [V,] 3, S, S) uint8 channels-last warped and changed by its photometric draw, `heatmaps` (B, [V,] K, h, h)
    and `joint_weight` (B, [V,] K) from kp2d with the batch's sigma; the device fields dropped. Any other batch
    is returned as it is."""
    if "heatmap_sigma" not in batch:
        return batch
    out = {k: v for k, v in batch.items() if k not in DEVICE_FIELDS}
    kp2d, sigma = batch["kp2d"], batch["heatmap_sigma"]
    out["heatmaps"], out["joint_weight"] = codec.encode(kp2d, sigma=sigma.reshape(-1, *[1] * (kp2d.ndim - 2)))
    if "warp" in batch:
        image = batch["image"]
        if "jpeg" in batch:
            image = decode_jpegs(image, batch["jpeg"], batch["key"])
        flat = image.flatten(0, -4).to(torch.float32)
        flat = warp_images(flat, batch["warp"].flatten(0, -3))
        flat = photometric_images(flat, batch["photometric"].flatten(0, -2), batch["noise_seed"])
        flat = flat.round_().to(torch.uint8).contiguous(memory_format=torch.channels_last)
        out["image"] = flat.view(image.shape)
    return out
