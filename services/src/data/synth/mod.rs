//! `mmsim synth`: recordings of a synthetic world with known causality, in the exact ActionSense
//! layout, plus the rendered first-person video of each; `mmsim prepare` takes them unchanged.
//!
//! The causal model is documented in [`world`]; [`render`] draws the camera; [`skeleton`] turns
//! the wearer's state into Xsens segment positions.

pub mod render;
pub mod skeleton;
pub mod world;

use std::path::{Path, PathBuf};

use hdf5::types::{FixedAscii, VarLenUnicode};
use ndarray::{Array2, Array3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::DataError;
use super::layout::{self, ACTIVITY_NAMES};
use super::video::Encoder;
use world::{Activity, SIM_HZ, State, Subject};

/// Nominal rates of the recorded streams, as in ActionSense.
pub const XSENS_HZ: f64 = 60.0;
pub const TACTILE_HZ: f64 = 30.0;
pub const GAZE_HZ: f64 = 120.0;
pub const VIDEO_FPS: f64 = 30.0;
/// Seconds since the epoch at which subject 0's recording starts.
const EPOCH_START: f64 = 1_656_000_000.0;

/// The two files of one synthetic recording.
#[derive(Debug, Clone)]
pub struct RecordingFiles {
    pub subject: u32,
    pub hdf5: PathBuf,
    pub video: PathBuf,
}

/// The video file that belongs to an ActionSense recording `S03.hdf5`.
pub fn video_path_for(hdf5: &Path) -> PathBuf {
    let stem = hdf5.file_stem().and_then(|s| s.to_str()).unwrap_or("recording");
    hdf5.with_file_name(format!("{stem}_eye-tracking-video-world_frame.mp4"))
}

/// Writes `subjects` recordings of `minutes` each into `out`.
pub fn synth(
    out: &Path,
    subjects: u32,
    minutes: f64,
    seed: u64,
    mut progress: impl FnMut(u32, usize, usize),
) -> Result<Vec<RecordingFiles>, DataError> {
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, e))?;
    let mut files = Vec::new();
    for id in 0..subjects {
        let hdf5 = out.join(format!("S{id:02}.hdf5"));
        let video = video_path_for(&hdf5);
        write_recording(&hdf5, &video, Subject::sample(id, seed), minutes * 60.0, seed, |i, n| {
            progress(id, i, n)
        })?;
        files.push(RecordingFiles { subject: id, hdf5, video });
    }
    Ok(files)
}

/// `'%Y-%m-%d %H:%M:%S.%f'` of seconds since the epoch (UTC), as ActionSense writes `time_str`.
pub fn time_string(t: f64) -> String {
    let secs = t.floor() as i64;
    let micros = ((t - secs as f64) * 1e6).round().min(999_999.0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}.{micros:06}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

struct Writer<'f> {
    file: &'f hdf5::File,
    path: &'f Path,
}

impl Writer<'_> {
    fn err(&self, at: &str, e: hdf5::Error) -> DataError {
        DataError::Write { file: self.path.to_path_buf(), path: at.to_string(), cause: e.to_string() }
    }

    fn device(&self, device: &str, class: &str) -> Result<hdf5::Group, DataError> {
        let g = match self.file.group(device) {
            Ok(g) => g,
            Err(_) => self.file.create_group(device).map_err(|e| self.err(device, e))?,
        };
        if g.attr("SensorStreamer class name").is_err() {
            let v: VarLenUnicode = class.parse().expect("ascii");
            g.new_attr::<VarLenUnicode>()
                .shape(())
                .create("SensorStreamer class name")
                .and_then(|a| a.write_scalar(&v))
                .map_err(|e| self.err(device, e))?;
        }
        Ok(g)
    }

    /// `/<device>/<stream>/{data, time_s, time_str}` with the stream's notes as attributes.
    fn stream<T: hdf5::H5Type, D: ndarray::Dimension>(
        &self,
        device: &str,
        class: &str,
        stream: &str,
        data: &ndarray::Array<T, D>,
        times: &[f64],
        notes: &[(&str, String)],
    ) -> Result<hdf5::Group, DataError> {
        let at = format!("/{device}/{stream}");
        let dev = self.device(device, class)?;
        let g = dev.create_group(stream).map_err(|e| self.err(&at, e))?;
        g.new_dataset_builder()
            .chunk(chunk_for(data.shape()))
            .with_data(data)
            .create("data")
            .map_err(|e| self.err(&format!("{at}/data"), e))?;
        let t = Array2::from_shape_vec((times.len(), 1), times.to_vec()).expect("n x 1");
        g.new_dataset_builder()
            .with_data(&t)
            .create("time_s")
            .map_err(|e| self.err(&format!("{at}/time_s"), e))?;
        let strs: Vec<FixedAscii<26>> = times
            .iter()
            .map(|&t| FixedAscii::from_ascii(time_string(t).as_bytes()).expect("26 ascii chars"))
            .collect();
        let strs = Array2::from_shape_vec((times.len(), 1), strs).expect("n x 1");
        g.new_dataset_builder()
            .with_data(&strs)
            .create("time_str")
            .map_err(|e| self.err(&format!("{at}/time_str"), e))?;
        for (k, v) in notes {
            let v: VarLenUnicode = v.parse().expect("unicode");
            g.new_attr::<VarLenUnicode>()
                .shape(())
                .create(*k)
                .and_then(|a| a.write_scalar(&v))
                .map_err(|e| self.err(&at, e))?;
        }
        Ok(g)
    }
}

fn chunk_for(shape: &[usize]) -> Vec<usize> {
    let mut c = shape.to_vec();
    let row: usize = shape[1..].iter().product::<usize>().max(1);
    c[0] = (65_536 / row).clamp(1, shape[0].max(1));
    c
}

fn headings(prefix: &str, n: usize) -> String {
    let items: Vec<String> = (0..n).map(|i| format!("'{prefix} {i}'")).collect();
    format!("[{}]", items.join(", "))
}

/// Times on a nominal rate with a little jitter, strictly increasing.
fn jittered_times(start: f64, duration: f64, hz: f64, jitter: f64, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let n = (duration * hz) as usize;
    let mut t = Vec::with_capacity(n);
    for k in 0..n {
        let j = if jitter > 0.0 { rng.random_range(-jitter..jitter) / hz } else { 0.0 };
        t.push(start + (k as f64 + 0.5) / hz + j);
    }
    t
}

/// The state at (or just before) recording time `t`.
pub fn state_at(states: &[State], t: f64) -> &State {
    let i = ((t * SIM_HZ).round() as usize).min(states.len() - 1);
    &states[i]
}

/// The pressure map of one glove: an ADC baseline with noise, plus palm and fingertip pressure
/// for the right hand in proportion to the grip force.
fn tactile_map(s: &State, right: bool, rng: &mut ChaCha8Rng) -> Array2<f32> {
    let noise = Normal::new(0.0, 2.0).unwrap();
    Array2::from_shape_fn((32, 32), |(r, c)| {
        let mut v = 530.0 + noise.sample(rng);
        if right {
            let g = |cr: f64, cc: f64, sd: f64| {
                (-((r as f64 - cr).powi(2) + (c as f64 - cc).powi(2)) / (2.0 * sd * sd)).exp()
            };
            let palm = g(21.0, 16.0, 5.0);
            let tips: f64 = [6.0, 12.0, 18.0, 24.0].iter().map(|&cc| g(4.0, cc, 2.0)).sum();
            v += s.force * 60.0 * (palm + s.closure * tips);
        }
        v as f32
    })
}

fn write_recording(
    hdf5_path: &Path,
    video_path: &Path,
    subject: Subject,
    duration: f64,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<(), DataError> {
    let activities = world::schedule(duration, subject.id, seed);
    let states = world::simulate(subject, &activities, duration, seed);
    let start = EPOCH_START + subject.id as f64 * 86_400.0;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (0x5717 + subject.id as u64));
    let _ = std::fs::remove_file(hdf5_path);
    let file = hdf5::File::create(hdf5_path)
        .map_err(|e| DataError::Open { file: hdf5_path.into(), cause: e.to_string() })?;
    let w = Writer { file: &file, path: hdf5_path };

    // EMG, 200 Hz: a Gaussian carrier under each channel's envelope, int8 range, with the rare
    // duplicate timestamp real Myo logs have.
    let carrier = Normal::new(0.0, 1.0).unwrap();
    for (arm, (device, stream)) in layout::EMG.iter().enumerate() {
        let mut times: Vec<f64> = (0..states.len()).map(|i| start + states[i].t).collect();
        for i in (997..times.len()).step_by(997) {
            times[i] = times[i - 1];
        }
        let data = Array2::from_shape_fn((states.len(), 8), |(i, c)| {
            (states[i].emg[arm][c] * 110.0 * carrier.sample(&mut rng)).round().clamp(-128.0, 127.0) as i32
        });
        let g = w.stream(
            device,
            "MyoStreamer",
            stream,
            &data,
            &times,
            &[("Data headings", headings("EMG Channel", 8))],
        )?;
        let t = Array2::from_shape_vec((times.len(), 1), times.clone()).expect("n x 1");
        g.new_dataset_builder()
            .with_data(&t)
            .create("time_s_original")
            .map_err(|e| w.err(&format!("/{device}/{stream}"), e))?;
    }

    // Xsens, 60 Hz: segment positions and the centre of mass, in cm.
    let xs_times = jittered_times(start, duration, XSENS_HZ, 0.0, &mut rng);
    let mut seg = Array3::<f64>::zeros((xs_times.len(), layout::N_SEGMENTS, 3));
    let mut com = Array2::<f64>::zeros((xs_times.len(), 3));
    for (i, &t) in xs_times.iter().enumerate() {
        let s = state_at(&states, t - start);
        let pts = skeleton::segments(s, &subject);
        for (k, p) in pts.iter().enumerate() {
            for d in 0..3 {
                seg[[i, k, d]] = p[d];
            }
        }
        let c = skeleton::centre_of_mass(s, &subject);
        for d in 0..3 {
            com[[i, d]] = c[d];
        }
    }
    let seg_names: Vec<String> = layout::BODY_SEGMENTS
        .iter()
        .map(|s| s.to_string())
        .chain(
            ["Left", "Right"]
                .iter()
                .flat_map(|h| layout::HAND_SEGMENTS.iter().map(move |f| format!("{h} {f}"))),
        )
        .collect();
    let g = w.stream(
        layout::SEGMENTS.0,
        "XsensStreamer",
        layout::SEGMENTS.1,
        &seg,
        &xs_times,
        &[("Data headings", format!("{seg_names:?}")), ("Units", "cm".into())],
    )?;
    let numbers = Array2::from_shape_fn((xs_times.len(), 1), |(i, _)| i as f64);
    g.new_dataset_builder()
        .with_data(&numbers)
        .create("xsens_sample_number")
        .map_err(|e| w.err("/xsens-segments/position_cm", e))?;
    w.stream(layout::COM.0, "XsensStreamer", layout::COM.1, &com, &xs_times, &[("Units", "cm".into())])?;

    // Tactile gloves, about 30 Hz with jitter.
    for (hand, (device, stream)) in layout::TACTILE.iter().enumerate() {
        let times = jittered_times(start, duration, TACTILE_HZ, 0.1, &mut rng);
        let mut data = Array3::<f32>::zeros((times.len(), 32, 32));
        for (i, &t) in times.iter().enumerate() {
            data.slice_mut(ndarray::s![i, .., ..]).assign(&tactile_map(
                state_at(&states, t - start),
                hand == 1,
                &mut rng,
            ));
        }
        w.stream(
            device,
            "TouchStreamer",
            stream,
            &data,
            &times,
            &[("Units", "ADC counts".into()), ("Range", "[0, 4095]".into())],
        )?;
    }

    // Gaze, 120 Hz.
    let times = jittered_times(start, duration, GAZE_HZ, 0.05, &mut rng);
    let gaze = Array2::from_shape_fn((times.len(), 2), |(i, d)| state_at(&states, times[i] - start).gaze[d]);
    w.stream(
        layout::GAZE.0,
        "EyeStreamer",
        layout::GAZE.1,
        &gaze,
        &times,
        &[("Data headings", "['x', 'y']".into())],
    )?;

    // World camera, 30 fps: timestamps in the file, frames in the MP4 beside it.
    let times = jittered_times(start, duration, VIDEO_FPS, 0.0, &mut rng);
    let stamps = Array2::from_shape_vec((times.len(), 1), times.clone()).expect("n x 1");
    w.stream(layout::VIDEO_WORLD.0, "EyeStreamer", layout::VIDEO_WORLD.1, &stamps, &times, &[])?;
    let mut enc = Encoder::create(video_path, render::WIDTH, render::HEIGHT, VIDEO_FPS)?;
    for (k, &t) in times.iter().enumerate() {
        enc.push(&render::render(state_at(&states, t - start)))?;
        if k % 300 == 0 {
            progress(k, times.len());
        }
    }
    enc.finish()?;
    progress(times.len(), times.len());

    write_activities(&w, &activities, start)?;
    Ok(())
}

/// `experiment-activities/activities`: a Start and a Stop row per activity, each carrying the
/// rating and notes, as the ActionSense experiment controller writes them.
fn write_activities(w: &Writer, activities: &[Activity], start: f64) -> Result<(), DataError> {
    let mut rows = Vec::new();
    let mut times = Vec::new();
    for a in activities {
        for (edge, t) in [("Start", a.start), ("Stop", a.end)] {
            for field in [ACTIVITY_NAMES[a.name_index], edge, a.rating, ""] {
                rows.push(FixedAscii::<500>::from_ascii(field.as_bytes()).expect("ascii label"));
            }
            times.push(start + t);
        }
    }
    let data = Array2::from_shape_vec((times.len(), 4), rows).expect("n x 4");
    w.stream(
        layout::ACTIVITIES.0,
        "ExperimentControlStreamer",
        layout::ACTIVITIES.1,
        &data,
        &times,
        &[("Data headings", "['Activity', 'Start/Stop', 'Valid', 'Notes']".into())],
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_strings_match_actionsense() {
        assert_eq!(time_string(0.0), "1970-01-01 00:00:00.000000");
        assert_eq!(time_string(1_656_000_000.25), "2022-06-23 16:00:00.250000");
        assert_eq!(time_string(951_782_400.5).len(), 26); // 2000-02-29
        assert_eq!(time_string(951_782_400.5), "2000-02-29 00:00:00.500000");
    }
}
