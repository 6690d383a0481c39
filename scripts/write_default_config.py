#!/usr/bin/env python3
"""Write configs/default.yaml from the typed config's defaults (evland3d/config.py is the one definition).

tests/test_config.py fails when the file and the dataclasses drift; run this after changing a default.
"""

from pathlib import Path

import yaml

from evland3d.config import Config, to_dict

out = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
out.write_text(yaml.safe_dump(to_dict(Config()), sort_keys=False))
print(f"wrote {out}")
