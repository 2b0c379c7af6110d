"""The attack registry: each attack class, registered with its config dataclass, in one line.

``@register_attack("gaussian", NoiseAttackConfig)`` on a class makes ``attack=gaussian``
build it: :func:`~mdrc_rl.transforms.attacks.factory.make_attack` passes every field of the
config as a keyword argument, except the fields the factory itself handles (``name``,
``detector``, ``knows_defense``, ``through_defense``). The config dataclass
(:mod:`mdrc_rl.configs.groups`) is the only place the attack's arguments and defaults are
written; it also says what noise level the attack implies (``noise_std()``).

Examples:
    >>> from mdrc_rl.transforms.attacks import ATTACKS
    >>> ATTACKS["gaussian"].cls.__name__, ATTACKS["gaussian"].arguments
    ('GaussianNoiseAttack', ('scale',))
    >>> ATTACKS["mad"].queries_policy, ATTACKS["pgd"].given
    (True, ('defense',))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

#: Config fields the factory handles itself: never passed to the attack class.
FACTORY_FIELDS = ("name", "detector", "knows_defense", "through_defense")


def scale_label(cfg) -> str:
    """The label of an attack with a ``scale`` (``gaussian_3.5``), or its bare name."""
    return f"{cfg['name']}_{float(cfg['scale'])}" if "scale" in cfg else str(cfg["name"])


@dataclass(frozen=True)
class AttackEntry:
    """What the factory needs of one attack."""

    name: str
    """The value of the config's ``name`` field (``gaussian``; ``mask_25`` is an option of ``sensor_failure``)."""
    cls: type
    """The attack transform."""
    config: type
    """Its config dataclass: the arguments and their defaults."""
    queries_policy: bool = False
    """Built as ``cls(policy, **arguments)``: it queries the controller."""
    seeded: bool = True
    """Takes ``seed`` (its draws are seeded with the episode's seed)."""
    given: tuple[str, ...] = ()
    """What else it is given by keyword: ``policy`` (the controller), ``defense`` (the defense it adapts to)."""
    label: Callable[[dict], str] = scale_label
    """A short, file-name-safe label of a config (display only; a record's key is its config's hash)."""

    @property
    def arguments(self) -> tuple[str, ...]:
        """The config fields passed to the class."""
        return tuple(f.name for f in dataclasses.fields(self.config) if f.name not in FACTORY_FIELDS)

    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.config))


#: Attack name -> its entry, filled by :func:`register_attack` as the attack modules load.
ATTACKS: dict[str, AttackEntry] = {}


def register_attack(name: str, config: type, *, queries_policy: bool = False, seeded: bool = True,
                    given: tuple[str, ...] = (), label: Callable[[dict], str] = scale_label):  # fmt: skip
    """Class decorator: register an attack transform under ``name`` with its config dataclass.

    Raises:
        ValueError: ``name`` is registered already, or the config's ``name`` field is not one
            that the option ``name`` can carry.
    """

    def register(cls: type) -> type:
        if name in ATTACKS and ATTACKS[name].cls is not cls:
            raise ValueError(f"attack {name!r} is registered already ({ATTACKS[name].cls.__name__})")
        if "name" not in {f.name for f in dataclasses.fields(config)}:
            raise ValueError(f"{config.__name__} needs a 'name' field to be an attack config")
        ATTACKS[name] = AttackEntry(name, cls, config, queries_policy, seeded, tuple(given), label)
        return cls

    return register
