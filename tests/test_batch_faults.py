"""sim.batch_faults: what each sensor fault does to the codes and counts the FPGA reads."""

import numpy as np
import pytest

from jointguard.sim.batch_faults import (AdcSaturated, AdcStuck, CurrentGainDrift, EncoderCountLoss, FAULT_CODES,
                                         fault_row)
from jointguard.sim.robot import load_robot
from jointguard.sim.sensors import CurrentDecoder


def test_gain_drift_scales_the_decoded_current_around_zero():
    decoder = CurrentDecoder.from_robot(load_robot("paper-2r"))
    fault = CurrentGainDrift(1, 0.25, 1.0, zero_code=float(decoder.zero_code[1]), max_code=int(decoder.max_code[1]))
    codes = np.array([2100, 2600], dtype=np.int64)
    counts = np.array([5, 7], dtype=np.int64)
    same, _ = fault.corrupt(0.5, codes, counts)
    np.testing.assert_array_equal(same, codes)           # before the onset
    drifted, kept = fault.corrupt(1.0, codes, counts)
    np.testing.assert_array_equal(kept, counts)
    assert drifted[0] == codes[0]
    ratio = decoder.current(drifted)[1] / decoder.current(codes)[1]
    assert ratio == pytest.approx(1.25, abs=decoder.amps_per_code[1] / decoder.current(codes)[1])


def test_stuck_holds_the_onset_code_and_saturated_reads_a_rail():
    stuck = AdcStuck(0, 0.1)
    first, _ = stuck.corrupt(0.1, np.array([1000, 2000]), np.array([0, 0]))
    later, _ = stuck.corrupt(0.2, np.array([1234, 2001]), np.array([0, 0]))
    assert first[0] == later[0] == 1000 and later[1] == 2001
    high, _ = AdcSaturated(1, 0.0, True, 4095).corrupt(0.0, np.array([1, 2]), np.array([0, 0]))
    low, _ = AdcSaturated(1, 0.0, False, 4095).corrupt(0.0, np.array([1, 2]), np.array([0, 0]))
    assert high[1] == 4095 and low[1] == 0


def test_encoder_loss_shifts_the_count_from_the_onset():
    fault = EncoderCountLoss(0, 300, 2.0)
    _, before = fault.corrupt(1.999, np.array([0]), np.array([1000]))
    _, after = fault.corrupt(2.0, np.array([0]), np.array([1000]))
    assert before[0] == 1000 and after[0] == 700


def test_rows_and_bad_values():
    assert fault_row(EncoderCountLoss(2, -40, 1.5)).tolist() == [FAULT_CODES[EncoderCountLoss], 2, 1.5, -40, 0, 0]
    with pytest.raises(ValueError, match="gain error"):
        CurrentGainDrift(0, -1.5, 0.0)
    with pytest.raises(ValueError, match="0 counts"):
        EncoderCountLoss(0, 0, 0.0)
    with pytest.raises(ValueError, match="onset"):
        AdcStuck(0, float("nan"))
