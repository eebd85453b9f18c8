"""The renderer: deterministic, sized by a parameter, and every feature that matters is visible at 112 px."""

from __future__ import annotations

import itertools

import pytest
from PIL import Image, ImageChops

from svll.sim import render
from svll.sim.catalogue import FIXTURES, OBJECTS, RECEPTACLES
from svll.sim.episode import make_instance
from svll.sim.render import (
    BACKGROUNDS,
    MIN_COLOUR_DISTANCE,
    RECEPTACLE_COLOURS,
    colour_distance,
    encode_png,
    render_view,
)
from svll.sim.views import ItemView, ReceptacleView, View, current_views


def _close(name: str, *, is_open: bool | None = None, is_on: bool | None = None,
           items: tuple[ItemView, ...] = (), held: str | None = None) -> View:
    t = RECEPTACLES[name]
    op = (False if is_open is None else is_open) if t.openable else None
    on = (False if is_on is None else is_on) if t.toggleable else None
    return View("close", None, (ReceptacleView(name, op, on, items if op is not False else (), op is not False),), held)


def _diff(a: Image.Image, b: Image.Image) -> int:
    """Pixels that differ."""
    d = ImageChops.difference(a, b).convert("L").point(lambda v: 255 if v else 0)
    return sum(1 for v in d.getdata() if v)


def test_size_is_a_parameter() -> None:
    view = _close("Fridge")
    assert render_view(view).size == (112, 112)
    assert render_view(view, 64).size == (64, 64)
    assert render_view(view, (448, 252)).size == (448, 252)
    with pytest.raises(ValueError):
        render_view(view, 8)


def test_same_view_same_bytes() -> None:
    view = _close("Microwave", is_open=True, items=(ItemView("Apple"),), held="Mug")
    assert encode_png(render_view(view)) == encode_png(render_view(view))


def test_receptacle_colours_are_far_apart_and_off_the_backgrounds() -> None:
    assert set(RECEPTACLE_COLOURS) == set(RECEPTACLES)
    assert {render.ROOM_WALL, render.ROOM_FLOOR, render.CLOSE_WALL, render.CLOSE_FLOOR, render.INTERIOR,
            render.OUTLINE, render.LIGHT, (255, 255, 255)} <= set(BACKGROUNDS)
    for a, b in itertools.combinations(RECEPTACLE_COLOURS, 2):
        assert colour_distance(RECEPTACLE_COLOURS[a], RECEPTACLE_COLOURS[b]) >= MIN_COLOUR_DISTANCE, (a, b)
    for name, c in RECEPTACLE_COLOURS.items():
        for bg in BACKGROUNDS:
            assert colour_distance(c, bg) >= MIN_COLOUR_DISTANCE, (name, bg)
    assert colour_distance((245, 245, 245), (236, 239, 241)) < 21  # the old white Fridge and SinkBasin
    assert colour_distance((0, 0, 0), (255, 255, 255)) == pytest.approx(764.8, abs=0.1)


def test_every_receptacle_type_looks_different() -> None:
    for kind in ("close", "room"):
        images = {}
        for name in RECEPTACLES:
            view = _close(name)
            if kind == "room":
                view = View("room", 1, view.receptacles, None)
            images[name] = render_view(view)
        for a, b in itertools.combinations(images, 2):
            assert _diff(images[a], images[b]) > (150 if kind == "close" else 40), (kind, a, b)


@pytest.mark.parametrize("name", [n for n, t in RECEPTACLES.items() if t.openable])
def test_open_and_closed_doors_differ_clearly(name: str) -> None:
    assert _diff(render_view(_close(name, is_open=False)), render_view(_close(name, is_open=True))) > 300
    room = lambda op: View("room", 2, _close(name, is_open=op).receptacles, None)  # noqa: E731
    assert _diff(render_view(room(False)), render_view(room(True))) > 60


def test_on_and_off_differ() -> None:
    for name in ("Microwave", "StoveBurner"):
        assert _diff(render_view(_close(name, is_on=False)), render_view(_close(name, is_on=True))) > 20
    for fixture, ftype in FIXTURES.items():
        off = _close(ftype.receptacles[0], items=(ItemView(fixture, False),))
        on = _close(ftype.receptacles[0], items=(ItemView(fixture, True),))
        assert _diff(render_view(off), render_view(on)) > 20, fixture


def test_every_object_has_a_distinct_visible_icon() -> None:
    empty = render_view(_close("DiningTable"))
    empty_room = render_view(View("room", 1, _close("DiningTable").receptacles, None))
    icons = {}
    for name in sorted(OBJECTS) + sorted(FIXTURES):
        item = ItemView(name, False if name in FIXTURES else None)
        img = render_view(_close("DiningTable", items=(item,)))
        assert _diff(img, empty) > 80, name  # legible at 112 px
        room = render_view(View("room", 1, _close("DiningTable", items=(item,)).receptacles, None))
        assert _diff(room, empty_room) > 25, name
        icons[name] = img
    for a, b in itertools.combinations(icons, 2):
        assert _diff(icons[a], icons[b]) > 40, (a, b)


def test_held_object_sits_in_the_top_right_corner() -> None:
    bare, held = render_view(_close("CounterTop")), render_view(_close("CounterTop", held="Apple"))
    box = ImageChops.difference(bare, held).getbbox()
    assert box is not None and box[0] >= 112 * 0.7 and box[3] <= 112 * 0.3


def test_labels_are_optional() -> None:
    view = _close("Fridge", is_open=True, items=(ItemView("Egg"),))
    assert _diff(render_view(view), render_view(view, labels=True)) > 50


def test_entrance_and_observe_frames_show_the_room() -> None:
    inst = make_instance(4, "transport")
    state = inst.start.clone()
    entrance = current_views(inst.scene, state)
    assert len(entrance) == 1 and {r.name for r in entrance[0].receptacles} == set(inst.scene.in_sector(0))
    state.frame = "observe"
    around = current_views(inst.scene, state)
    assert len(around) == 3
    shown = {r.name for v in (*entrance, *around) for r in v.receptacles}
    assert shown == set(inst.scene.receptacles)
    # Room views show objects in plain view only; close-ups show everything inside an open receptacle.
    for v in (*entrance, *around):
        for rv in v.receptacles:
            assert all(i.name in inst.scene.exposed or i.name in FIXTURES for i in rv.items)
