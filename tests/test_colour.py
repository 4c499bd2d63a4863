"""The colour path: RGB rendering and files, loading by channel count, the content check, per-image
standardisation, and streaming inference of a 3-channel network equal to its batch forward pass."""
import cv2
import numpy as np
import pytest
import torch
import yaml

from hybrid_vio.config import from_dict
from hybrid_vio.datasets.kitti import load_kitti_odometry, write_kitti_image
from hybrid_vio.inference import StreamingPredictor
from hybrid_vio.front_end import image_has_content
from hybrid_vio.synthetic.config import SyntheticDatasetConfig
from hybrid_vio.synthetic.generate import generate_dataset
from hybrid_vio.synthetic.render import LUMA, Renderer, intrinsics_from_fov
from hybrid_vio.synthetic.world import FlatGround, build_world
from hybrid_vio.windows import prepare_image, to_channels
from network.config import ModelConfig
from network.model import VioNet
from network.visual_encoder import standardize_pairs
from test_training import TINY_MODEL


@pytest.fixture(scope="module")
def colour_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("colour")
    ds = from_dict({"camera": {"color": True, "width": 96, "height": 32},
                    "sequences": [{"name": "00", "seed": 4, "duration_s": 2.0},
                                  {"name": "01", "seed": 5, "duration_s": 2.0,
                                   "conditions": {"light": "low_light", "wet_ground": True}}]},
                   SyntheticDatasetConfig)
    generate_dataset(root, ds, progress=False)
    return root


def test_colour_radiance_is_the_grey_radiance_in_colour():
    """Every surface's chroma has luminance 1, so the luminance of a colour render is the grey render."""
    from hybrid_vio.synthetic.config import WorldConfig
    path = np.stack([np.linspace(0, 60, 61), np.zeros(61), np.zeros(61)], axis=1)
    world = build_world(path, WorldConfig(), np.random.default_rng(0), ground=FlatGround())
    renderer = Renderer(world, intrinsics_from_fov(96, 32, 81.6), wet=True)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera looking along +x of the z-up world
    T[:3, 3] = [5.0, 0.0, 1.65]
    grey = renderer.render(T)
    colour = renderer.render_color(T)
    assert colour.shape == (32, 96, 3)
    np.testing.assert_allclose(colour @ LUMA.astype(np.float32), grey, rtol=1e-5, atol=1e-6)
    assert np.abs(colour[..., 0] - colour[..., 2]).mean() > 0.02  # and it is colour: red and blue differ


def test_generator_writes_rgb_into_image_2_and_the_loader_reads_by_channels(colour_data):
    folder = colour_data / "sequences" / "00"
    assert (folder / "image_2").is_dir() and not (folder / "image_0").exists()
    rgb = load_kitti_odometry(colour_data, "00", image_channels=3).images.read(5)
    grey = load_kitti_odometry(colour_data, "00").images.read(5)
    assert rgb.shape == (32, 96, 3) and grey.shape == (32, 96)
    assert np.abs(to_channels(rgb, 1).astype(int) - grey).max() <= 1  # OpenCV's two grey conversions
    # the sky (top rows) is blue, in RGB order
    top = rgb[:3].reshape(-1, 3).astype(float).mean(axis=0)
    assert top[2] > top[0] + 10


def test_rgb_files_round_trip_in_rgb_order_and_both_folders_are_chosen_by_channels(tmp_path, colour_data):
    import shutil
    root = tmp_path / "data"
    shutil.copytree(colour_data, root)
    image = np.zeros((32, 96, 3), np.uint8)
    image[:, :, 0] = 200  # red
    write_kitti_image(root, "00", 3, image)
    assert cv2.imread(str(root / "sequences/00/image_2/000003.png"))[0, 0].tolist() == [0, 0, 200]  # BGR on disk
    assert load_kitti_odometry(root, "00", image_channels=3).images.read(3)[0, 0].tolist() == [200, 0, 0]
    write_kitti_image(root, "00", 3, np.full((32, 96), 77, np.uint8))  # a grey camera 0 next to it
    for k in range(len(load_kitti_odometry(root, "00"))):
        if not (root / f"sequences/00/image_0/{k:06d}.png").exists():
            write_kitti_image(root, "00", k, np.full((32, 96), 77, np.uint8))
    assert load_kitti_odometry(root, "00").images.read(3)[0, 0] == 77  # grey network: image_0
    assert load_kitti_odometry(root, "00", image_channels=3).images.read(3)[0, 0].tolist() == [200, 0, 0]


def test_content_check_on_colour_frames(colour_data):
    frames = {}
    for name in ("00", "01"):
        seq = load_kitti_odometry(colour_data, name, image_channels=3)
        frames[name] = [seq.images.read(k) for k in range(0, len(seq), 4)]
        assert all(image_has_content(f) for f in frames[name])  # every rendered frame, low light included
    frame = frames["00"][0]  # clear day
    assert not image_has_content(np.zeros_like(frame))
    assert not image_has_content(np.full_like(frame, 255))
    assert not image_has_content(np.clip(frame.astype(int) * 8, 0, 255).astype(np.uint8))
    assert not image_has_content(np.broadcast_to(np.array([180, 40, 90], np.uint8), frame.shape).copy())
    # a saturated red is not a clipped pixel: only pixels clipped in all channels count
    red = frame.copy()
    red[..., 0] = 255
    assert image_has_content(red)


def test_per_image_standardisation():
    g = torch.Generator().manual_seed(0)
    grey = torch.rand(5, 2, 16, 24, generator=g)
    per_channel = (grey - grey.mean(dim=(2, 3), keepdim=True)) / (grey.std(dim=(2, 3), keepdim=True) + 1e-3)
    assert torch.equal(standardize_pairs(grey, 1), per_channel)  # grey: exactly the standardisation of before
    pairs = torch.rand(5, 6, 16, 24, generator=g)
    out = standardize_pairs(pairs, 3)
    images = out.reshape(5, 2, 3, 16, 24)
    torch.testing.assert_close(images.mean(dim=(2, 3, 4)), torch.zeros(5, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(images.std(dim=(2, 3, 4)), torch.ones(5, 2), atol=5e-3, rtol=0)  # std + 1e-3
    exposed = pairs.clone()
    exposed[:, 3:] = 0.6 * exposed[:, 3:] + 0.1  # the second image exposed differently: same input to conv1
    torch.testing.assert_close(standardize_pairs(exposed, 3), out, atol=1e-2, rtol=0)  # (up to the 1e-3 of std)
    cast = pairs.clone()
    cast[:, 3] *= 0.5  # its red channel halved: a colour change, which stays visible
    assert (standardize_pairs(cast, 3) - out)[:, 3:].abs().mean() > 0.1


def test_streaming_a_colour_network_equals_its_forward_pass():
    cfg = yaml.safe_load(TINY_MODEL)
    cfg["visual"]["image_channels"] = 3
    cfg = from_dict(cfg, ModelConfig)
    torch.manual_seed(0)
    model = VioNet(cfg).eval()
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (cfg.seq_len + 1, 32, 64, 3), dtype=np.uint8)
    imu = rng.normal(0, 1, (cfg.seq_len, cfg.inertial.n_imu, 6)).astype(np.float32)
    predictor = StreamingPredictor(model)
    for k in range(cfg.seq_len):
        pose6, var = predictor.push(frames[k:k + 2], imu[k])
    images = torch.from_numpy(frames.transpose(0, 3, 1, 2).astype(np.float32) / 255.0)[None]
    with torch.no_grad():
        pose, logvar = model(images, torch.from_numpy(imu)[None])
    np.testing.assert_allclose(pose6, pose[0, -1].numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(var, torch.exp(logvar[0, -1]).numpy(), rtol=1e-4, atol=1e-9)
    # grey frames into a colour network: their level in all three channels, as prepare_image gives them
    grey = frames[..., 1]
    predictor.reset()
    streamed = [predictor.push(grey[k:k + 2], imu[k])[0] for k in range(cfg.seq_len)]
    predictor.reset()
    replicated = [predictor.push(np.stack([prepare_image(f, 32, 64, 3) for f in grey[k:k + 2]]), imu[k])[0]
                  for k in range(cfg.seq_len)]
    np.testing.assert_array_equal(streamed, replicated)
