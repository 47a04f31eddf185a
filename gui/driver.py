# SPDX-License-Identifier: GPL-3.0-or-later
"""`make gui-test`, inside the Debian chroot: the Bake button pressed in a real Blender window.

Starts Xvfb, installs the extension zip into a fresh Blender profile, opens Blender with ``startup.py``
(which builds the demo scene and reports the window's state to ``state.json``), and then drives it only
with real X input events (xdotool: pointer motion, clicks, wheel, keys). What the user sees is read from
screenshots of the X root window (ImageMagick ``import``), the status bar through OCR (tesseract).

Prints one PASS/FAIL line per check and exits 1 if any failed (2 if it could not start).
Standard library only: it runs on the chroot's Python.
"""
import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
# The theme colour startup.py gives operator buttons (passed in GUITEST_BUTTON_RGB): one value that nothing
# else in the Properties editor draws, so the Bake button is found in a screenshot. 2/255 bluer than the
# default grey (84, 84, 84): the screenshots look as Blender does.
BUTTON_RGB = (84, 84, 86)

DISPLAY = ":77"
SCREEN_W, SCREEN_H = 1920, 1080
RESULTS = []


def check(name, ok, detail=""):
    RESULTS.append((name, bool(ok)))
    print(f"{'PASS' if ok else 'FAIL'}: {name}" + (f" ({detail})" if detail else ""), flush=True)
    return ok


def log(msg):
    print(f"  {msg}", flush=True)


# -- X and screenshots -------------------------------------------------------------------------------
def xdo(*args):
    subprocess.run(["xdotool", *map(str, args)], check=True, env=XENV)


class Shot:
    """A screenshot of the X root window (or of a rectangle of it): RGB bytes, read from a PPM made by
    ImageMagick. Coordinates are the screen's in either case."""

    def __init__(self, path_png=None, rect=None):
        args = ["import", "-window", "root"]
        self.ox, self.oy = 0, 0
        if rect:
            x, y, w, h = rect
            args += ["-crop", f"{w}x{h}+{x}+{y}"]
            self.ox, self.oy = x, y
        ppm = subprocess.run(args + ["-depth", "8", "ppm:-"], check=True, capture_output=True, env=XENV).stdout
        m = re.match(rb"P6\s+(\d+)\s+(\d+)\s+(\d+)\s", ppm)
        self.w, self.h = int(m.group(1)), int(m.group(2))
        self.px = ppm[m.end():]
        self.ppm = ppm
        if path_png:
            self.save(path_png)

    def save(self, path, crop=None):
        args = ["convert", "ppm:-"]
        if crop:
            x, y, w, h = crop
            args += ["-crop", f"{w}x{h}+{x - self.ox}+{y - self.oy}", "+repage"]
        subprocess.run(args + [path], input=self.ppm, check=True)

    def rgb(self, x, y):
        i = 3 * ((y - self.oy) * self.w + x - self.ox)
        return self.px[i], self.px[i + 1], self.px[i + 2]


def ocr(shot, rect, scale=3):
    """Text in a screen rectangle (x, y, w, h), read by tesseract from an enlarged crop turned to dark text
    on light, twice: in grey, and cut at a threshold (the status bar's report banners are on colour)."""
    x, y, w, h = rect
    tmp = os.path.join(WORK, "ocr.png")
    texts = []
    for extra in ([], ["-threshold", "60%"]):
        subprocess.run(["convert", "ppm:-", "-crop", f"{w}x{h}+{x - shot.ox}+{y - shot.oy}", "+repage",
                        "-resize", f"{scale * 100}%",
                        "-colorspace", "Gray", "-negate", *extra, tmp], input=shot.ppm, check=True)
        r = subprocess.run(["tesseract", tmp, "-", "--psm", "6"], capture_output=True, text=True)
        texts.append(" ".join(r.stdout.split()))
    return " | ".join(texts)


# -- Blender's state -----------------------------------------------------------------------------------
def state():
    try:
        with open(os.path.join(WORK, "state.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def fresh_state(after=None, timeout=10):
    """The next state.json written after time ``after`` (default now): Blender's main loop is alive."""
    after = time.time() if after is None else after
    end = time.time() + timeout
    while time.time() < end:
        s = state()
        if s and s["t"] > after:
            return s
        time.sleep(0.05)
    raise TimeoutError("Blender wrote no state for %.0f s (hung or crashed)" % timeout)


_cmd_n = [0]


def command(**c):
    _cmd_n[0] += 1
    name = f"{_cmd_n[0]:04d}.json"
    tmp = os.path.join(WORK, "cmd", name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(c, f)
    os.replace(tmp, os.path.join(WORK, "cmd", name))
    done = os.path.join(WORK, "done", name)
    end = time.time() + 20
    while not os.path.exists(done):
        if time.time() > end:
            raise TimeoutError(f"Blender did not answer {c}")
        time.sleep(0.05)
    with open(done) as f:
        res = json.load(f)
    if not res["ok"]:
        raise RuntimeError(f"{c} failed in Blender: {res['error']}")
    time.sleep(0.4)  # a redraw
    return res


# Blender's window coordinates have their origin at the window's bottom left; X's at the screen's top left.
def win_geometry():
    out = subprocess.run(["xdotool", "search", "--onlyvisible", "--name", "Blender", "getwindowgeometry"],
                         capture_output=True, text=True, env=XENV).stdout
    m = re.search(r"Position: (\d+),(\d+).*?Geometry: (\d+)x(\d+)", out, re.S)
    return tuple(map(int, m.groups())) if m else None


def region_rect(s, area_type, region_type="WINDOW"):
    """Screen rectangle (x, y, w, h) of a region, from the layout Blender reports."""
    wx, wy, ww, wh = GEOM
    for a in s["areas"]:
        if a["type"] == area_type:
            for r in a["regions"]:
                if r["type"] == region_type:
                    return wx + r["x"], wy + wh - (r["y"] + r["h"]), r["w"], r["h"]
    return None


def area_rect(s, area_type):
    wx, wy, ww, wh = GEOM
    for a in s["areas"]:
        if a["type"] == area_type:
            return wx + a["x"], wy + wh - (a["y"] + a["h"]), a["w"], a["h"]
    return None


def centre(rect):
    x, y, w, h = rect
    return x + w // 2, y + h // 2


def find_button(shot, rect, rgb=BUTTON_RGB, tol=0):
    """The operator buttons in a rectangle: runs of rows where most pixels have the buttons' theme colour.

    Returns a list of (cx, cy, width, height) in screen pixels."""
    x0, y0, w, h = rect
    rows = []
    for y in range(y0, y0 + h):
        xs = [x for x in range(x0, x0 + w, 2)
              if all(abs(c - t) <= tol for c, t in zip(shot.rgb(x, y), rgb))]
        rows.append((y, xs) if len(xs) * 2 > 0.35 * w else None)
    found, run = [], []
    for item in rows + [None]:
        if item is not None:
            run.append(item)
        elif run:
            xs = [x for _, row in run for x in row]
            found.append(((min(xs) + max(xs)) // 2, (run[0][0] + run[-1][0]) // 2, max(xs) - min(xs),
                          len(run)))
            run = []
    return found


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--zip", required=True)
    ap.add_argument("--work", default="/tmp/guitest")
    ap.add_argument("--shots", required=True, help="folder for the screenshots")
    ap.add_argument("--explore", action="store_true", help="start, take one screenshot, stop")
    args = ap.parse_args()
    global WORK, XENV, GEOM, SHOTS
    WORK, SHOTS = args.work, args.shots
    shutil.rmtree(WORK, ignore_errors=True)
    os.makedirs(WORK)
    os.makedirs(os.path.join(args.shots, "debug"), exist_ok=True)
    profile = os.path.join(WORK, "profile")
    env = dict(os.environ, BLENDER_USER_RESOURCES=profile, GUITEST_DIR=WORK, GUITEST_BUTTON_RGB=",".join(map(str, BUTTON_RGB)), LIBGL_ALWAYS_SOFTWARE="1")
    XENV = dict(env, DISPLAY=DISPLAY)
    procs = []
    try:
        xvfb = subprocess.Popen(["Xvfb", DISPLAY, "-screen", "0", f"{SCREEN_W}x{SCREEN_H}x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=open(os.path.join(WORK, "xvfb.log"), "w"))
        procs.append(xvfb)
        for _ in range(100):
            if os.path.exists(f"/tmp/.X11-unix/X{DISPLAY[1:]}"):
                break
            time.sleep(0.1)
        r = subprocess.run(["blender", "--background", "--factory-startup", "--command", "extension", "install-file",
                            "--repo", "user_default", "--enable", args.zip], env=env, capture_output=True, text=True)
        ok = r.returncode == 0 and "Installed" in r.stdout
        if not check("install the zip into a fresh profile", ok, r.stdout.strip().splitlines()[-1] if ok else
                     (r.stdout + r.stderr)[-800:]):
            return 2
        blog = open(os.path.join(WORK, "blender.log"), "w")
        blender = subprocess.Popen(["blender", "--window-geometry", "0", "0", str(SCREEN_W), str(SCREEN_H),
                                    "--python", os.path.join(HERE, "startup.py")],
                                   env=XENV, stdout=blog, stderr=subprocess.STDOUT)
        procs.append(blender)
        global BLENDER_PID
        BLENDER_PID = blender.pid
        s = fresh_state(after=0, timeout=120)
        end = time.time() + 60
        while not s["setup"] and time.time() < end:
            s = fresh_state()
        if not check("Blender opens with the extension enabled and the demo scene",
                     s["setup"] and s["addon"] and not s["setup_error"] and "Floor" in s["objects"],
                     f"Blender {s['blender']}, Python {s['python']}" + (f": {s['setup_error']}" if s["setup_error"]
                                                                         else "")):
            return 2
        GEOM = win_geometry()
        log(f"window at {GEOM}, layout {json.dumps(s['window'])}")
        time.sleep(2)
        if args.explore:  # for a person: Blender stays up on DISPLAY for 15 minutes
            Shot(os.path.join(args.shots, "explore.png"))
            print(json.dumps(s["window"]), flush=True)
            time.sleep(900)
            return 0
        try:
            return run_checks(args)
        except Exception as exc:  # a check that could not finish is a failure, with its reason
            import traceback

            traceback.print_exc()
            check("the checks run to the end", False, f"{type(exc).__name__}: {exc}")
            return 1
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


# -- the checks ------------------------------------------------------------------------------------------
def written(s):
    """What a bake left in the file: colour attributes named DETP*, UV maps named DETP_Lightmap, new images."""
    out = []
    for name, o in s["objects"].items():
        out += [f"{name}: attribute {a}" for a in o.get("attrs", []) if a.startswith("DETP")]
        out += [f"{name}: UV map {u}" for u in o.get("uv", []) if u == "DETP_Lightmap"]
    out += [f"image {im}" for im in s["images"] if im not in ("Render Result", "Viewer Node")]
    return out


def workers_alive():
    """The bake's worker processes still running: Blender's descendants whose command line names worker.py."""
    parent = {}
    cmdline = {}
    for d in glob.glob("/proc/[0-9]*"):
        try:
            stat = open(d + "/stat").read()
            parent[int(d[6:])] = int(stat.rsplit(")", 1)[1].split()[1])
            cmdline[int(d[6:])] = open(d + "/cmdline", "rb").read().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue

    def under_blender(pid):
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == BLENDER_PID:
                return True
        return False

    return [f"{pid}: " + b" ".join(cmd).decode(errors="replace")[:200] for pid, cmd in cmdline.items()
            if any(c.endswith(b"worker.py") or c.endswith(b"detp_addon.worker") for c in cmd)
            and under_blender(pid)]


def wait_for(pred, timeout, what):
    end = time.time() + timeout
    while time.time() < end:
        s = fresh_state()
        if pred(s):
            return s
    raise TimeoutError(f"waited {timeout:.0f} s for {what}")


def park_mouse(s):
    """Pointer over the 3D viewport: off the Bake button (hover changes its colour), focus in Blender."""
    x, y = centre(region_rect(s, "VIEW_3D"))
    xdo("mousemove", x, y)
    time.sleep(0.3)


def region_pixels(shot, rect):
    x, y, w, h = rect
    x -= shot.ox
    return b"".join(shot.px[3 * ((yy - shot.oy) * shot.w + x):3 * ((yy - shot.oy) * shot.w + x + w)]
                    for yy in range(y, y + h))


def settled(timeout=20):
    """A state written after Blender has handled the input sent so far: the Properties editor's scroll
    position the same in three states in a row, at least 0.6 s apart (Blender may lag on a busy machine)."""
    end = time.time() + timeout
    views = []
    while time.time() < end:
        s = fresh_state()
        views.append((s["t"], s["properties_view"]))
        recent = [v for t_, v in views if t_ > s["t"] - 0.6]
        if len(views) >= 3 and all(v == s["properties_view"] for _, v in views[-3:]) and \
                views[-3][0] <= s["t"] - 0.6 + 0.25 and len(recent) >= 2:
            return s
        time.sleep(0.1)
    raise TimeoutError("the Properties editor kept scrolling")


def scroll_properties_to_end(s):
    """Wheel down over the Properties editor until it scrolls no more (DETP Bake is near the end of Render
    Properties; at the end its whole panel shows)."""
    x, y, w, h = region_rect(s, "PROPERTIES")
    s = settled()
    for step in range(40):
        xdo("mousemove", x + w // 2, y + h // 2)
        time.sleep(0.2)
        xdo("click", "--repeat", 5, "--delay", 40, 5)  # wheel down: scroll the panels up
        time.sleep(0.3)
        before, s = s["properties_view"], settled()
        if s["properties_view"] == before:
            break
    park_mouse(s)
    return s


def locate_bake(s):
    """The one operator button wholly inside the Properties editor, from a screenshot taken while the
    editor stands still (the theme gives operator buttons a colour nothing else there has)."""
    rect = region_rect(s, "PROPERTIES")
    x, y, w, h = rect
    for attempt in range(5):
        park_mouse(s)
        s0 = settled()
        shot = Shot()
        s1 = fresh_state()
        if s1["properties_view"] != s0["properties_view"]:
            continue
        found = [b for b in find_button(shot, rect) if b[3] >= 12 and y + 4 < b[1] - b[3] // 2
                 and b[1] + b[3] // 2 < y + h - 4]
        if len(found) == 1:
            return found[0], shot
        break
    shot.save(os.path.join(SHOTS, "locate-failed.png"))
    raise RuntimeError(f"no Bake button found in the Properties editor at {rect}: found {found}")


def status_rect(s):
    """The status bar: a global area, not in screen.areas; it fills the window below the lowest area."""
    wx, wy, ww, wh = GEOM
    bottom = min(a["y"] for a in s["areas"])
    return wx, wy + wh - bottom, ww, bottom


def status_text(shot, s):
    return ocr(shot, status_rect(s))


def wait_text(rect_of, pattern, timeout=6.0, scale=3, wiggle=True):
    """Screenshots of a rectangle until OCR of one matches ``pattern`` or ``timeout`` seconds pass.

    Before each shot the pointer moves by one pixel and back (``wiggle``): under Xvfb, Blender redraws
    the status bar for a new report only at its next event (a user's hand on the mouse provides it).
    Shots are half a second apart at least: taken faster, Blender showed no report banners at all.
    Returns (match or None, the text read last, its screenshot)."""
    end = time.time() + timeout
    last, text, shot = None, "", None
    while shot is None or time.time() < end:
        if wiggle:
            xdo("mousemove_relative", "--", 1, 0)
            xdo("mousemove_relative", "--", -1, 0)
        time.sleep(0.5)
        shot = Shot(rect=rect_of)
        if shot.px == last:
            continue
        last = shot.px
        if DEBUG:
            shot.save(os.path.join(SHOTS, "debug", f"wait-{time.time():.1f}.png"))
        text = ocr(shot, rect_of, scale=scale)
        m = re.search(pattern, text, re.I | re.S)
        if m:
            return m, text, shot
    return None, text, shot


_clicks = [0]
DEBUG = bool(os.environ.get("GUITEST_DEBUG"))


def press_bake(s, pos=None):
    """A left click on the Bake button, found again first (the panels move when the settings change).

    Before the click, the button must show its hover highlight: then Blender has the pointer over it (on a
    busy machine Blender may handle the motion late, and a click sent before lands where the pointer was)."""
    if pos is None:
        (x, y, w, h), _ = locate_bake(s)
        probe = (x - w // 3, y)  # a pixel of the button's face, left of its icon and text
    else:
        x, y = pos
        probe = None
    xdo("mousemove", x, y)
    if probe is not None:
        end = time.time() + 10
        while Shot(rect=(probe[0], probe[1], 1, 1)).rgb(*probe) == BUTTON_RGB:
            if time.time() > end:
                raise RuntimeError("the Bake button shows no hover highlight under the pointer")
            xdo("mousemove_relative", "--", 1, 0)
            time.sleep(0.3)
    else:
        time.sleep(1.0)
    _clicks[0] += 1
    log(f"click {_clicks[0]} at ({x}, {y})")
    if DEBUG:
        Shot(os.path.join(SHOTS, "debug", f"click-{_clicks[0]:02d}.png"))
    xdo("mousedown", 1)
    time.sleep(0.08)
    xdo("mouseup", 1)


def start_bake(s):
    """Press Bake and wait for the bake to run; returns (state, note). If the click reached no button (it
    happens about once a run under Xvfb on a busy machine: Blender takes the click where the pointer was
    before), the selection is put back and the button pressed once more, and the note says so."""
    note = ""
    for attempt in range(2):
        press_bake(s)
        try:
            return wait_for(lambda s: s["runner"] is not None, 10, "the bake to start"), note
        except TimeoutError:
            Shot(os.path.join(SHOTS, "debug", f"lost-click-{_clicks[0]:02d}.png"))
            sel = [n for n, o in fresh_state()["objects"].items() if o["selected"]]
            note = f"click {_clicks[0]} started no bake (selection then: {sel}); pressed again"
            log(note)
            command(op="select", which="meshes")
    raise TimeoutError("two clicks on Bake started no bake")


def near_pointer(s, w=760, h=220):
    """A rectangle around the pointer, where Blender opens the popup of an operator's error report."""
    out = subprocess.run(["xdotool", "getmouselocation"], capture_output=True, text=True, env=XENV).stdout
    px, py = (int(v) for v in re.findall(r"[xy]:(\d+)", out)[:2])
    x0, y0 = max(0, px - w + 120), max(0, py - h // 2)
    return x0, y0, min(w, SCREEN_W - x0), min(h, SCREEN_H - y0)


def bad_input(name, s, expect, shots, pos=None, popup=True):
    """Press Bake on bad input: the reason shows (in the popup at the pointer, then in the status bar) and
    nothing runs or is written."""
    before = time.time()
    press_bake(s, pos)
    slug = re.sub(r"\W+", "-", name.lower())
    if popup:
        m, text, shot = wait_text(near_pointer(s), expect, timeout=5)
        Shot(os.path.join(shots, f"gui-bad-{slug}.png"))  # the whole screen, the popup still open
        check(f"bad input, {name}: a report at the pointer says why", m, f"read {text!r}")
    park_mouse(s)  # the popup closes when the pointer leaves it
    m, text, shot = wait_text(status_rect(s), expect, timeout=5)
    check(f"bad input, {name}: the status bar says why", m, f"read {text!r}")
    s = fresh_state(after=before + 1.5)
    w = written(s)
    check(f"bad input, {name}: no bake runs and nothing is written", s["runner"] is None and not w and
          not workers_alive(), f"runner {s['runner']}, written {w}, workers {workers_alive()}")
    time.sleep(1.0)
    return shot


def viewport_tint(s, save=None):
    """The 3D viewport in Attribute colour mode, nothing selected: mean (R - G) over its left half minus
    the same over its right half. The Cornell box's red wall is on the left, its green wall on the right."""
    command(op="select", which="none")
    command(op="color_type", value="VERTEX")  # "Attribute" in the UI
    park_mouse(s)
    time.sleep(1.0)
    shot = Shot(save)
    x, y, w, h = region_rect(s, "VIEW_3D")
    sums = [0.0, 0.0]
    counts = [0, 0]
    for yy in range(y + h // 4, y + 3 * h // 4, 3):
        for xx in range(x + w // 4, x + 3 * w // 4, 3):
            r_, g_, b_ = shot.rgb(xx, yy)
            side = 0 if xx < x + w // 2 else 1
            sums[side] += r_ - g_
            counts[side] += 1
    command(op="color_type", value="MATERIAL")
    command(op="select", which="meshes")
    return sums[0] / counts[0] - sums[1] / counts[1]


def zoom_check(target, s):
    """The UI answers while the worker runs: the wheel over the viewport zooms it, which redraws it."""
    park_mouse(s)
    s0 = fresh_state()
    xdo("click", "--repeat", 3, "--delay", 80, 5)
    time.sleep(1.0)
    s1 = fresh_state()
    check(f"{target}: the viewport zooms and redraws during the bake",
          s1["redraws"] > s0["redraws"] and abs(s1["view_distance"] - s0["view_distance"]) > 1e-3
          and s1["runner"] and s1["runner"]["state"] == "RUNNING",
          f"{s1['redraws'] - s0['redraws']} redraws, view distance {s0['view_distance']:.2f} -> "
          f"{s1['view_distance']:.2f}, bake at {s1['runner'] and s1['runner']['fraction']:.0%}")
    xdo("click", "--repeat", 3, "--delay", 80, 4)  # zoom back
    time.sleep(0.3)


def run_checks(args):
    shots = args.shots
    s = fresh_state()
    park_mouse(s)
    xdo("key", "Escape")  # the splash screen of a fresh profile
    time.sleep(1.0)
    s = scroll_properties_to_end(fresh_state())
    (bx, by, bw, bh), shot = locate_bake(s)
    check("the Bake button is found in Render Properties > DETP Bake", True,
          f"at ({bx}, {by}), {bw}x{bh} px, theme colour {BUTTON_RGB}")
    pos = (bx, by)
    shot.save(os.path.join(shots, "gui-panel.png"))

    # -- bad input ------------------------------------------------------------------------------
    command(op="select", which="none")
    bad_input("nothing selected", fresh_state(), r"Bake failed: nothing\s+selected", shots)
    command(op="select", which="meshes+light")
    bad_input("a light selected with the meshes", fresh_state(), r"Bake failed: .CeilingLight. is a light, not a "
              r"mesh", shots)
    command(op="select", which="meshes")
    park_mouse(s)
    xdo("key", "Tab")  # into Edit Mode, as a user does
    try:
        s = wait_for(lambda s: s["mode"] == "EDIT_MESH", 10, "Edit Mode")
        try:
            locate_bake(s)
        except RuntimeError:
            # A greyed-out button (poll() refused) has another colour; Blender says why only in its tooltip.
            check("bad input, Edit Mode: the Bake button can be pressed and says why", False,
                  "the button is greyed out in Edit Mode: Blender gives the reason in its tooltip only, "
                  "no report in the status bar")
        else:
            bad_input("Edit Mode", s, r"Bake failed: .*Object Mode", shots)
    finally:
        park_mouse(s)
        xdo("key", "Tab")
        s = wait_for(lambda s: s["mode"] == "OBJECT", 10, "Object Mode")

    # -- Esc on a running bake, colour attributes and lightmaps --------------------------------------
    for target, extra in (("VERTEX_COLORS", {}), ("IMAGE_TEXTURES", {"resolution": 128})):
        command(op="set", props=dict(target=target, photons=30_000_000, **extra))
        try:
            s, note = start_bake(fresh_state())
            s = wait_for(lambda s: s["runner"] and "photons" in s["runner"]["message"], 120,
                         "the bake to trace photons")
        except TimeoutError as exc:
            check(f"{target}: the bake starts and reports its photons", False, str(exc))
            continue
        m, status, shot = wait_text(status_rect(s), r"DETP bake \d+%: .*\(Esc to cancel\)")
        check(f"{target}: progress in the status bar", m, f"read {status!r}" + (f"; {note}" if note else ""))
        m, panel, shot = wait_text(region_rect(s, "PROPERTIES"), r"\d+%.*Press Esc to cancel", scale=2)
        check(f"{target}: progress in the panel", m, f"read {panel[-160:]!r}")
        if target == "VERTEX_COLORS":
            Shot(os.path.join(shots, "gui-progress.png"))
        if target == "IMAGE_TEXTURES":
            # No zoom here: after a wheel zoom during the bake, Blender 4.3.2 shows no report banner for
            # the Esc (seen by hand too); this run checks the banner of an Esc alone.
            park_mouse(s)
            xdo("key", "Escape")
        else:
            zoom_check(target, s)
            xdo("key", "Escape")
        m, status, shot = wait_text(status_rect(s), r"Bake cancel")  # Blender may elide the rest
        try:
            s = wait_for(lambda s: s["runner"] is None, 15, "the bake to end after Esc")
        except TimeoutError as exc:
            check(f"{target}: Esc cancels", False, str(exc))
            continue
        w = written(s)
        check(f"{target}: Esc cancels and the status bar says so", m, f"read {status!r}")
        check(f"{target}: nothing written after Esc (no DETP attribute, no DETP_Lightmap UV map, no image)",
              not w, "; ".join(w))
        time.sleep(0.5)
        check(f"{target}: the worker process is gone after Esc", not workers_alive(), " ".join(workers_alive()))

    # -- a bake to the end --------------------------------------------------------------------------
    command(op="set", props=dict(target="VERTEX_COLORS", photons=1_000_000))
    tint_before = viewport_tint(s)
    t0 = time.time()
    try:
        s, note = start_bake(fresh_state())
        park_mouse(s)
        s = wait_for(lambda s: s["runner"] is None, 600, "the bake to finish")
    except TimeoutError as exc:
        check("the bake runs to the end", False, str(exc))
        return 1
    meshes = [n for n, o in s["objects"].items() if o["type"] == "MESH"]
    missing = [n for n in meshes if "DETP_Lighting" not in s["objects"][n]["attrs"]
               or s["objects"][n]["active_color"] != "DETP_Lighting"]
    check("the bake runs to the end and writes DETP_Lighting on every mesh (the active colour attribute)",
          not missing, f"{time.time() - t0:.1f} s" + (f"; missing on {missing}" if missing else "")
          + (f"; {note}" if note else ""))
    check("no DETP_Lightmap UV map after the colour-attribute bake", not any(
        "DETP_Lightmap" in s["objects"][n]["uv"] for n in meshes))
    m, status, shot = wait_text(status_rect(s), r"Baked \d+ object")
    check("the status bar reports the bake", m, f"read {status!r}")
    m, panel, shot = wait_text(region_rect(s, "PROPERTIES"), r"Last bake: [\d.]+ s", scale=2, timeout=2)
    Shot(os.path.join(shots, "gui-last-bake.png"))
    check("the panel shows the last bake", s["last_bake"] and m,
          f"last_bake {s['last_bake']!r}; read {panel[:300]!r}")
    tint = viewport_tint(s, os.path.join(shots, "gui-result.png"))
    check("the viewport in Attribute colour mode shows the bake: red bleeds on the left, green on the right",
          tint - tint_before > 4, f"mean (R-G) left minus right: {tint:.1f} after the bake, {tint_before:.1f} "
          "before it (Attribute mode, same view); Blender's window colour-manages the attribute")
    return 0


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGTERM, lambda *a: sys.exit(3))  # so that Blender and Xvfb are stopped too
    code = main()
    failed = [n for n, ok in RESULTS if not ok]
    print(f"gui-test: {len(RESULTS) - len(failed)} passed, {len(failed)} failed" +
          (": " + "; ".join(failed) if failed else ""))
    sys.exit(code or (1 if failed else 0))
