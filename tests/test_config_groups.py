"""EnvConfig's option groups: every flat option in exactly one group, the groups built from the
validated options and rebuilt by dataclasses.replace."""

import dataclasses
import pickle

from formation_env.envs.options import GROUPS, UNGROUPED
from formation_env.envs.task import EnvConfig


def test_every_option_in_one_group():
    grouped = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(grouped) == len(set(grouped))
    assert sorted([*grouped, *UNGROUPED]) == sorted(EnvConfig.__dataclass_fields__)


def test_groups_follow_the_validated_options():
    cfg = EnvConfig.make("tetrahedron", obs_noise=1, dropout=0.25, act_delay=2)
    assert cfg.sensing.obs_noise == 1.0 and isinstance(cfg.sensing.obs_noise, float)
    assert cfg.sensing.obs_links  # defaults to on with dropout
    assert cfg.sensing.needs_rng and cfg.sensing.model
    assert cfg.actuation.act_delay == 2 and cfg.integration.substeps == cfg.substeps
    new = dataclasses.replace(cfg, dropout=0.0, obs_links=False, obs_noise=0.0)
    assert not new.sensing.needs_rng and not new.sensing.model
    assert pickle.loads(pickle.dumps(cfg)).sensing == cfg.sensing
    assert "sensing" not in repr(cfg) and "sensing" not in dataclasses.asdict(cfg)
