//! Streams onto the video frame clock: linear interpolation for continuous signals, nearest
//! sample for discrete ones. A target time outside a stream, or inside one of its gaps longer
//! than `max_gap`, has no value.

/// How a stream is carried between its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interp {
    Linear,
    Nearest,
}

/// Resamples `values` (rows of `dim`, one per `time`, both sorted) at the sorted times `at`.
pub fn resample(
    time: &[f64],
    values: &[f64],
    dim: usize,
    at: &[f64],
    interp: Interp,
    max_gap: f64,
) -> Vec<Option<Vec<f64>>> {
    assert_eq!(values.len(), time.len() * dim, "one row of {dim} values per timestamp");
    let mut out = Vec::with_capacity(at.len());
    let mut j = 0; // time[j] <= t < time[j + 1]
    for &t in at {
        if time.is_empty() || t < time[0] || t > time[time.len() - 1] {
            out.push(None);
            continue;
        }
        while j + 1 < time.len() && time[j + 1] <= t {
            j += 1;
        }
        if j + 1 == time.len() {
            // t is the last sample's time exactly.
            out.push(Some(values[j * dim..(j + 1) * dim].to_vec()));
            continue;
        }
        let (t0, t1) = (time[j], time[j + 1]);
        if t1 - t0 > max_gap {
            out.push(None);
            continue;
        }
        let row = |k: usize| &values[k * dim..(k + 1) * dim];
        out.push(Some(match interp {
            Interp::Nearest => row(if t - t0 <= t1 - t { j } else { j + 1 }).to_vec(),
            Interp::Linear => {
                let w = if t1 > t0 { (t - t0) / (t1 - t0) } else { 0.0 };
                row(j).iter().zip(row(j + 1)).map(|(a, b)| a + (b - a) * w).collect()
            }
        }));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_matches_a_hand_computed_interpolation() {
        let time = [0.0, 1.0, 3.0];
        let values = [0.0, 10.0, 2.0, 20.0, 6.0, 0.0]; // two channels
        let got = resample(&time, &values, 2, &[0.25, 1.0, 2.5], Interp::Linear, 10.0);
        // 0.25: 0 + 0.25*(2-0) = 0.5, 10 + 0.25*(20-10) = 12.5
        // 2.5: 2 + 0.75*(6-2) = 5, 20 + 0.75*(0-20) = 5
        assert_eq!(got, vec![Some(vec![0.5, 12.5]), Some(vec![2.0, 20.0]), Some(vec![5.0, 5.0])]);
    }

    #[test]
    fn nearest_takes_the_closer_sample() {
        let got = resample(&[0.0, 1.0], &[3.0, 7.0], 1, &[0.4, 0.6], Interp::Nearest, 10.0);
        assert_eq!(got, vec![Some(vec![3.0]), Some(vec![7.0])]);
    }

    #[test]
    fn outside_the_stream_or_in_a_gap_there_is_no_value() {
        let got =
            resample(&[0.0, 1.0, 5.0], &[0.0, 1.0, 5.0], 1, &[-0.1, 0.5, 3.0, 5.0, 5.1], Interp::Linear, 2.0);
        assert_eq!(got, vec![None, Some(vec![0.5]), None, Some(vec![5.0]), None]);
    }
}
