"""The validation-curve helper behind the pretraining comparison (python -m taxpose_cli.curves)."""

from __future__ import annotations

import json

from taxpose_cli import curves


def _run(path, vals):
    path.mkdir()
    lines = [{"step": 10, "loss": 1.0}]
    lines += [{"step": s, "val_rot_err_deg": r, "val_trans_err_m": t} for s, r, t in vals]
    (path / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")


def test_curves_table_holds_the_shared_steps_and_the_png_is_written(tmp_path, capsys):
    _run(tmp_path / "a", [(250, 90.0, 0.3), (500, 20.0, 0.05), (750, 10.0, 0.02)])
    _run(tmp_path / "b", [(250, 60.0, 0.2), (500, 8.0, 0.01)])
    code = curves.main([f"no pretraining={tmp_path / 'a'}", f"pretrained={tmp_path / 'b'}",
                        "-o", str(tmp_path / "c.png"), "--json", str(tmp_path / "c.json")])
    assert code == 0
    table = json.loads((tmp_path / "c.json").read_text())
    assert table["steps"] == [250, 500]
    assert table["pretrained"]["val_rot_err_deg"] == [60.0, 8.0]
    assert table["no pretraining"]["val_trans_err_m"] == [0.3, 0.05]
    assert table["runs"]["pretrained"] == str(tmp_path / "b")
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "| 500 | 20.0 / 5.0 | 8.0 / 1.0 |" in out


def test_max_step_and_bad_runs(tmp_path, capsys):
    _run(tmp_path / "a", [(250, 90.0, 0.3), (500, 20.0, 0.05)])
    assert sorted(curves.read_curves(tmp_path / "a", max_step=300)["val_rot_err_deg"]) == [250]
    assert curves.main([f"x={tmp_path / 'missing'}", "-o", str(tmp_path / "c.png")]) == 2
    assert "no such metrics file" in capsys.readouterr().err
    assert curves.main([str(tmp_path / "a"), "-o", str(tmp_path / "c.png")]) == 2
    assert "expected LABEL=RUN_DIR" in capsys.readouterr().err
    assert not (tmp_path / "c.png").exists()


def test_time_axis_draws_error_against_minutes_of_several_runs(tmp_path, capsys, monkeypatch):
    for name, rate in (("old", 30.0), ("new", 10.0)):
        (tmp_path / name).mkdir()
        lines = [{"step": s, "val_rot_err_deg": 100.0 / s, "val_trans_err_m": 0.1 / s, "elapsed_s": rate * s}
                 for s in (250, 500, 750)]
        (tmp_path / name / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    drawn = {}
    real = curves.draw

    def spy(runs, out, title=None, x="step"):
        from matplotlib.axes import Axes

        plotted = []
        orig = Axes.plot
        monkeypatch.setattr(Axes, "plot", lambda self, xs, ys, **k: plotted.append((k["label"], list(xs)))
                            or orig(self, xs, ys, **k))
        real(runs, out, title, x)
        drawn["x"] = plotted

    monkeypatch.setattr(curves, "draw", spy)
    code = curves.main([f"old={tmp_path / 'old'}", f"new={tmp_path / 'new'}", "--x", "time",
                        "-o", str(tmp_path / "t.png"), "--json", str(tmp_path / "t.json")])
    assert code == 0
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # both runs, both panels, x in minutes: 250 steps at 10 s/step = 41.7 min
    assert ("new", [250 * 10 / 60, 500 * 10 / 60, 750 * 10 / 60]) in drawn["x"]
    assert ("old", [250 * 30 / 60, 500 * 30 / 60, 750 * 30 / 60]) in drawn["x"] and len(drawn["x"]) == 4
    table = json.loads((tmp_path / "t.json").read_text())
    assert table["new"]["elapsed_min"][0] == 250 * 10 / 60
    # a run without the clock cannot be drawn against time
    _run(tmp_path / "noclock", [(250, 90.0, 0.3)])
    assert curves.main([f"a={tmp_path / 'noclock'}", "--x", "time", "-o", str(tmp_path / "u.png")]) == 2
    assert "lack elapsed_s" in capsys.readouterr().err


def test_more_runs_than_ten_get_distinct_colours_and_one_legend_beside(tmp_path, monkeypatch):
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    names = [f"r{i}" for i in range(12)]
    for i, name in enumerate(names):
        _run(tmp_path / name, [(250, 90.0 - i, 0.3), (500, 20.0 + i, 0.05)])
    colours, legends = {}, []
    orig_plot, orig_fig_legend, orig_ax_legend = Axes.plot, Figure.legend, Axes.legend
    monkeypatch.setattr(Axes, "plot", lambda self, xs, ys, **k: colours.setdefault(k["label"], k["color"])
                        and orig_plot(self, xs, ys, **k))
    monkeypatch.setattr(Figure, "legend",
                        lambda self, *a, **k: legends.append("figure") or orig_fig_legend(self, *a, **k))
    monkeypatch.setattr(Axes, "legend",
                        lambda self, *a, **k: legends.append("axes") or orig_ax_legend(self, *a, **k))
    assert curves.main([f"{n}={tmp_path / n}" for n in names] + ["-o", str(tmp_path / "m.png")]) == 0
    assert sorted(colours) == sorted(names) and len(set(colours.values())) == 12  # tab10 would repeat two
    assert legends == ["figure"]  # one legend for both panels, in its own column
    png = (tmp_path / "m.png").read_bytes()
    assert int.from_bytes(png[16:20], "big") == 1300  # the wider figure: 13 in at 100 dpi
