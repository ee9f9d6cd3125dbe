import json

import pytest

from sandwich_rl import JEPAWorldModel, WorldModelConfig
from sandwich_rl.inspect import describe, main

CARD = """# m

## Planning success (results/frozen/m)

| condition | arm | success (%) | episodes |
|---|---|---|---|
| `pusht/none` | frozen | 14.0 | 50 |
| `pusht/kv2x` | sandwich | 12.5 | 40 |
"""


@pytest.fixture
def checkpoint(tmp_path):
    wm = JEPAWorldModel(WorldModelConfig.preset("cpu-push", image_size=64))
    wm.save(tmp_path / "m", metadata={"data": "data/pusht_slow", "steps": 4000})
    (tmp_path / "m" / "README.md").write_text(CARD)
    return tmp_path / "m"


def test_inspect_reports_counts_hash_provenance_and_card_rows(checkpoint, capsys):
    info = describe(checkpoint)
    wm = JEPAWorldModel.from_checkpoint(checkpoint)
    assert info["hash"] == wm.checkpoint_hash
    assert info["arms"]["sandwich"] == 99_520 and info["arms"]["frozen"] == 0
    assert info["parameters"]["total"] == sum(p.numel() for p in wm.parameters()) == sum(info["parameters"]["parts"].values())
    assert info["provenance"] == {"data": "data/pusht_slow", "steps": 4000}
    assert info["success"] == [{"condition": "pusht/none", "arm": "frozen", "success": 14.0, "episodes": 50},
                               {"condition": "pusht/kv2x", "arm": "sandwich", "success": 12.5, "episodes": 40}]
    assert info["action_statistics"]["std"] == [1.0] * 10
    main([str(checkpoint), "--json"])
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(info))
    main([str(checkpoint)])
    text = capsys.readouterr().out
    assert "99,520" in text and wm.checkpoint_hash in text and "pusht/kv2x" in text


def test_inspect_of_a_directory_that_is_no_checkpoint_names_it(tmp_path):
    with pytest.raises(SystemExit, match=f"{tmp_path}.*model.safetensors"):
        main([str(tmp_path)])
