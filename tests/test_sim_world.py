"""The block world: seeded scenes, the camera convention, rendering and pick-and-place."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from selfrevision.sim.config import CameraSettings, EmbodiedConfig, SceneSpec
from selfrevision.sim.scenes import PALETTE, build_cases, scene_blocks, write_case_table
from selfrevision.sim.world import ActionError, BlockSpec, BlockWorld, Camera
from tests.fixtures.sim import fast_config


@pytest.fixture(scope="module")
def world():
    with BlockWorld(fast_config().world) as w:
        yield w


def test_paper_cases_are_112_and_scenes_are_seeded():
    config = EmbodiedConfig()
    cases = build_cases(config)
    assert len(cases) == 112
    assert sorted({c.n_blocks for c in cases}) == [6, 8]
    assert sum(c.n_blocks == 6 for c in cases) == 56
    spec = config.scenes[0]
    assert scene_blocks(spec, config.world) == scene_blocks(spec, config.world)
    assert scene_blocks(spec, config.world) != scene_blocks(SceneSpec(name="other", n_blocks=6, seed=1), config.world)
    for scene in config.scenes:
        blocks = scene_blocks(scene, config.world)
        assert len({b.colour for b in blocks}) == len(blocks)  # unique colours
        assert all(0 < b.u < 1 and 0 < b.v < 1 for b in blocks)
    assert cases[0].items.endswith(f", and {cases[0].block_names[-1]}")


def test_case_table_has_the_published_columns(tmp_path):
    config = fast_config(goals=["x", "rainbow"])
    cases = build_cases(config)
    path = write_case_table(cases, {s.name: f"{s.name}.png" for s in config.scenes}, tmp_path / "cases.csv")
    lines = path.read_text().splitlines()
    assert lines[0] == "case_id,User_Input,Image_Path,items,n_blocks"
    assert len(lines) == 1 + len(cases) == 17
    assert "Form a rainbow." in lines[2]


def test_camera_convention_mat_corners():
    """(0, 0) of the table is at the image's bottom-left, (1, 1) at its top-right."""
    config = EmbodiedConfig()
    with BlockWorld(config.world) as w:
        cam, frame = w.camera, w.frame
        bottom_left = cam.project((*frame.to_world(0, 0), w.table_z))
        top_right = cam.project((*frame.to_world(1, 1), w.table_z))
        bottom_right = cam.project((*frame.to_world(1, 0), w.table_z))
        assert bottom_left[0] < 0.5 and bottom_left[1] > 0.5
        assert top_right[0] > 0.5 and top_right[1] < 0.5
        assert bottom_right[0] > 0.5 and bottom_right[1] > 0.5
        for xy in ([0.1, -0.2], [-0.15, 0.05]):
            image = cam.project((*xy, frame.block_top_z))
            assert np.allclose(cam.unproject(image, frame.block_top_z), xy, atol=1e-6)
    # the camera needs no simulation
    assert Camera(CameraSettings()).project((0.0, -0.075, 0.625)) == pytest.approx(bottom_left, abs=0.6)


def test_render_shows_each_block_where_the_camera_projects_it(world, tmp_path):
    blocks = scene_blocks(EmbodiedConfig().scenes[4], world.settings)
    world.reset(blocks)
    render = world.render(segmentation=True)
    h, w = render.segmentation.shape
    assert render.rgb.shape == (h, w, 3)
    Image.fromarray(render.rgb).save(tmp_path / "scene.png")
    for block in blocks:
        x, y, z = world.world_position(block.name)
        ix, iy = world.camera.project((x, y, z + world.settings.block_size_m / 2))
        px, py = int(ix * w), int(iy * h)
        assert render.segmentation[py, px] == world.body_id(block.name)
        pixel = render.rgb[py, px].astype(float)
        # shading scales the colour: the nearest palette colour by direction is the block's own
        cosine = {c: np.dot(pixel, rgba[:3]) / (np.linalg.norm(pixel) * np.linalg.norm(rgba[:3]))
                  for c, rgba in PALETTE.items()}
        assert max(cosine, key=cosine.get) == block.colour


def test_pick_place_moves_the_block_precisely_and_only_it(world):
    blocks = [BlockSpec("red block", "red", PALETTE["red"], 0.2, 0.2), BlockSpec("blue block", "blue",
                                                                              PALETTE["blue"], 0.8, 0.8, 0.4)]
    world.reset(blocks)
    steps = world.sim_steps
    world.pick_place("red block", world.table_to_world(0.6, 0.35))
    assert world.sim_steps - steps <= 2 * world.settings.travel_steps + 5 * world.settings.vertical_steps + 20
    positions = world.positions()
    assert positions["red block"] == pytest.approx((0.6, 0.35), abs=0.015)
    assert positions["blue block"] == pytest.approx((0.8, 0.8), abs=0.005)
    x, y, z = world.world_position("red block")
    assert z == pytest.approx(world.table_z + world.settings.block_size_m / 2, abs=0.003)  # resting, upright


def test_primitives_refuse_unknown_blocks_and_off_mat_targets(world):
    world.reset([BlockSpec("red block", "red", PALETTE["red"], 0.5, 0.5)])
    with pytest.raises(ActionError, match="unknown object 'green block'"):
        world.pick_place("green block", (0.0, 0.0))
    with pytest.raises(ActionError, match="off the mat"):
        world.pick_place("red block", (2.0, 0.0))
    assert world.positions()["red block"] == pytest.approx((0.5, 0.5), abs=0.005)


def test_conf_file_holds_the_schema_defaults_and_takes_overrides():
    from selfrevision.errors import ConfigError
    from selfrevision.sim.config import load_embodied_config

    assert load_embodied_config() == EmbodiedConfig()
    config = load_embodied_config(["goals=[x,rainbow]", "world.camera.width=64", "sandbox.cpu_s=2"])
    assert config.goals == ["x", "rainbow"] and config.world.camera.width == 64 and config.sandbox.cpu_s == 2
    with pytest.raises(ConfigError, match="unknown goals"):
        load_embodied_config(["goals=[pentagon]"])
