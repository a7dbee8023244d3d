"""The training runtime shared by stage 1 and stage 2: CSV rows and moving optimiser states between devices."""

from __future__ import annotations

import torch

from poserefine.train.runtime import to_device, write_rows_csv


def test_rows_csv_has_the_union_of_columns_in_first_seen_order(tmp_path):
    rows = [{"epoch": 0, "val_add_recall": 0.5}, {"epoch": 1, "train_total": 2.0, "val_add_recall": 0.75}]
    write_rows_csv(tmp_path / "epochs.csv", rows)
    assert (tmp_path / "epochs.csv").read_text().splitlines() == [
        "epoch,val_add_recall,train_total", "0,0.5,", "1,0.75,2.0"]
    write_rows_csv(tmp_path / "none.csv", [])
    assert not (tmp_path / "none.csv").exists()


def test_to_device_moves_nested_tensors_and_keeps_the_rest():
    state = {"state": {0: {"exp_avg": torch.ones(2, dtype=torch.float64)}}, "param_groups": [{"lr": 1e-4, "params": [0]}],
             "steps": [torch.zeros(1)]}
    moved = to_device(state, torch.device("meta"))
    assert moved["state"][0]["exp_avg"].device.type == "meta" and moved["state"][0]["exp_avg"].dtype == torch.float64
    assert moved["steps"][0].device.type == "meta"
    assert moved["param_groups"] == [{"lr": 1e-4, "params": [0]}]
