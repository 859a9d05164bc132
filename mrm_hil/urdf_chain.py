"""A profile's URDF as the chain of its joint modules, read from the XML alone: checked when a
profile is loaded (mrm_hil/config.py), without importing Pinocchio (the model built on it is
mrm_hil/model/urdf_model.py). `arm.urdf` is a shipped URDF's name (profiles/urdf/: mrm2, mrm3) or a
path ending in .urdf, relative to the profile file that names it."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path


def shipped_urdfs() -> list[str]:
    folder = resources.files("mrm_hil.profiles") / "urdf"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".urdf")) if folder.is_dir() else []


def is_shipped_name(value: str) -> bool:
    """A shipped URDF's name rather than a path (no ".urdf", no "/")."""
    return not value.endswith(".urdf") and "/" not in value


def shipped_urdf(name: str) -> Path:
    """The shipped URDF of that name; UrdfError naming the shipped ones."""
    path = Path(str(resources.files("mrm_hil.profiles") / "urdf" / f"{name}.urdf"))
    if not path.is_file():
        raise UrdfError(f"{name!r} is neither a shipped URDF ({', '.join(shipped_urdfs()) or 'none'}) nor a path "
                        "ending in .urdf")
    return path


class UrdfError(ValueError):
    """A URDF that cannot be the profile's arm; the message is one line naming file and element."""


@dataclass(frozen=True)
class ChainJoint:
    """A driven joint of the chain: its URDF name, the link it moves, that link's own mass."""

    name: str
    child_link: str
    mass_kg: float


@dataclass(frozen=True)
class UrdfChain:
    """What a URDF says of the profile's arm, read from its XML alone (no Pinocchio: a profile is
    checked when it is loaded, and a session that does not need the model does not import it)."""

    path: Path
    joints: tuple[ChainJoint, ...]  # the driven ones, base first (the profile's order)
    locked: tuple[str, ...]  # the movable joints the profile does not drive (locked at 0)
    fixed: tuple[str, ...]  # fixed joints (frames)
    base_link: str
    tip_link: str


def read_urdf_chain(path: str | Path, joint_names, base_link: str, tip_link: str) -> UrdfChain:
    """The chain from base_link to tip_link through the driven joints (in the profile's order);
    UrdfError (one line, naming the file and the element) for what cannot be the profile's arm."""
    path = Path(path)
    where = f"URDF {path}"
    if not path.is_file():
        raise UrdfError(f"{where}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise UrdfError(f"{where}: not XML: {e}") from None
    if root.tag != "robot":
        raise UrdfError(f"{where}: the root element is <{root.tag}>, not <robot>")
    links = {link.get("name"): link for link in root.findall("link")}
    joints = {}
    parent_of = {}  # child link -> (joint name, parent link)
    for element in root.findall("joint"):
        name, parent, child = element.get("name"), element.find("parent"), element.find("child")
        if parent is None or child is None or parent.get("link") not in links or child.get("link") not in links:
            raise UrdfError(f"{where}: <joint name=\"{name}\">: its parent or child link is not in the file")
        joints[name] = element
        parent_of[child.get("link")] = (name, parent.get("link"))
    for link in (base_link, tip_link):
        if link not in links:
            raise UrdfError(f"{where}: no <link name=\"{link}\"> (base and tip frames are links of the file)")
    path_up = []  # the joints from the tip up to the base
    link = tip_link
    while link != base_link:
        if link not in parent_of:
            raise UrdfError(f"{where}: tip link \"{tip_link}\" is not downstream of base link \"{base_link}\"")
        joint, link = parent_of[link]
        path_up.append(joint)
    on_chain = list(reversed(path_up))
    chain = []
    for name in joint_names:
        element = joints.get(name)
        if element is None:
            raise UrdfError(f"{where}: no <joint name=\"{name}\"> (its joints: {', '.join(sorted(joints)) or 'none'})")
        kind = element.get("type")
        if kind != "revolute":
            raise UrdfError(f"{where}: <joint name=\"{name}\" type=\"{kind}\">: a joint module here is revolute, "
                            "with limits (a continuous, prismatic, planar or floating joint is not supported)")
        if name not in on_chain:
            raise UrdfError(f"{where}: <joint name=\"{name}\"> is not on the chain from \"{base_link}\" to \"{tip_link}\"")
        child = element.find("child").get("link")
        inertial = links[child].find("inertial")
        if inertial is None or inertial.find("mass") is None:
            raise UrdfError(f"{where}: <link name=\"{child}\"> (moved by joint {name}) has no <inertial> with a <mass>: "
                            "its mass and inertia are needed")
        chain.append(ChainJoint(name, child, float(inertial.find("mass").get("value", "nan"))))
    order = [on_chain.index(name) for name in joint_names]
    if order != sorted(order):
        raise UrdfError(f"{where}: the profile's joints {list(joint_names)} are not in the chain's order from the base "
                        f"({[n for n in on_chain if n in set(joint_names)]})")
    movable_on_chain = [n for n in on_chain if joints[n].get("type") != "fixed" and n not in set(joint_names)]
    if movable_on_chain:
        raise UrdfError(f"{where}: <joint name=\"{movable_on_chain[0]}\"> between \"{base_link}\" and \"{tip_link}\" is "
                        "movable and no joint module drives it")
    locked = tuple(n for n, e in joints.items() if e.get("type") not in ("fixed",) and n not in set(joint_names))
    fixed = tuple(n for n, e in joints.items() if e.get("type") == "fixed")
    return UrdfChain(path, tuple(chain), locked, fixed, base_link, tip_link)
