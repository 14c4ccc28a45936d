"""Leaderboard writers (AV1 h5, AV2 parquet), a readable JSON and the scene->world conversion."""
from .av1_h5 import read_av1_h5, write_av1_h5
from .av2_parquet import read_av2_parquet, write_av2_parquet
from .frames import to_scene, to_world, to_world_batched
from .json_writer import read_scenario_json, scenario_record, write_scenario_json

__all__ = [
    "write_av1_h5", "read_av1_h5", "write_av2_parquet", "read_av2_parquet",
    "to_world", "to_scene", "to_world_batched",
    "write_scenario_json", "read_scenario_json", "scenario_record",
]
