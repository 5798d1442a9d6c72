"""Learning curves from TensorBoard logs (fdl.analysis.learning_curves): the curve read back is the
one written, and the plateau is the first step within the tolerance of the best value."""

import pytest
from torch.utils.tensorboard import SummaryWriter

from fdl.analysis.learning_curves import curve, plateau


def test_the_curve_read_back_is_the_one_written_and_its_plateau_is_found(tmp_path):
    values = [1.0, 0.5, 0.3, 0.26, 0.25, 0.255]
    writer = SummaryWriter(str(tmp_path / "tb"))
    for i, v in enumerate(values):
        writer.add_scalar("val/loss", v, global_step=250 * (i + 1))
    writer.close()
    points = curve(tmp_path, "val/loss")
    assert [s for s, _ in points] == [250 * (i + 1) for i in range(6)]
    assert [v for _, v in points] == pytest.approx(values)
    found = plateau(points, tolerance=0.05)
    assert (found["best_step"], found["plateau_step"], found["last_step"]) == (1250, 1000, 1500)
    with pytest.raises(ValueError, match="no scalar 'val/flow_loss'"):
        curve(tmp_path, "val/flow_loss")
