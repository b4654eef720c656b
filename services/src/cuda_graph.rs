//! CUDA graphs of burn work: a computation captured once and replayed with one launch.
//!
//! A batch-1 denoising step is paced by the host, which issues each of its operations through
//! burn-fusion's and CubeCL's threads (docs/BENCHMARKS.md). Captured into a graph (the patched
//! cubecl-cuda's `begin_capture` / `end_capture`), a whole clip is one launch and the host only
//! writes the inputs and reads the output. What the capture recorded is what every launch does:
//! - the inputs are the tensors made with [`Recorder::input`], whose host buffers each
//!   [`Graph::run`] rewrites; every other upload made while capturing (a timestep, the noise the
//!   sampler draws) repeats the value it had;
//! - the computation must not read tensors back to the host or branch on their values, and
//!   should have run once before (first uses compile kernels and make cuBLAS's and cuDNN's
//!   handles and plans, which the bench and the test keep out of a capture);
//! - tensors made before the capture are read by it, so they must outlive the graph and must
//!   not be moved into the capture (an operation may then reuse their memory in place);
//! - the graph holds the device memory that was free when the capture ended, since its
//!   intermediate results live there: memory made afterwards comes from new pages.

use std::sync::mpsc;
use std::thread::ThreadId;

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use burn_cubecl::CubeBackend;
use burn_fusion::FusionBackend;
use burn_fusion::client::GlobalFusionClient;
use cubecl::Runtime;
use cubecl::cuda::{CapturedGraph, CudaDevice, CudaRuntime};
use cubecl::stream_id::StreamId;

use crate::backend::Gpu;

type FusionRuntime = <CubeBackend<CudaRuntime, f32, i32, u8> as FusionBackend>::FusionRuntime;

#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("capturing a CUDA graph: {0}")]
    Capture(String),
    #[error("the graph has {expected} inputs; {given} were given")]
    InputCount { expected: usize, given: usize },
    #[error("input {index} of the graph is {expected:?} f32; it was given {given:?} {dtype:?}")]
    InputShape { index: usize, expected: Vec<usize>, given: Vec<usize>, dtype: DType },
    #[error("a graph is launched from the thread that captured it (its CUDA stream)")]
    OtherThread,
    #[error("reading the graph's output: {0}")]
    Read(String),
}

/// Makes the inputs of a capture.
pub struct Recorder {
    device: CudaDevice,
    shapes: Vec<Vec<usize>>,
}

impl Recorder {
    /// A tensor with `data` (as f32) that each [`Graph::run`] replaces with its next input.
    pub fn input<const D: usize>(&mut self, data: TensorData) -> Tensor<Gpu, D> {
        let data = data.convert::<f32>();
        self.shapes.push(data.shape.to_vec());
        CudaRuntime::client(&self.device).submit_on_server(|server, stream| server.mark_inputs(stream, 1));
        Tensor::from_data(data, &self.device)
    }
}

/// A captured computation with its output tensor.
pub struct Graph<const D: usize> {
    graph: CapturedGraph,
    shapes: Vec<Vec<usize>>,
    output: Tensor<Gpu, D>,
    device: CudaDevice,
    thread: ThreadId,
}

/// Runs `f` once, capturing its device work into a graph, which computes its result at each
/// [`Graph::run`]. A capture records the work without running it.
pub fn capture<const D: usize>(
    device: &CudaDevice,
    f: impl FnOnce(&mut Recorder) -> Tensor<Gpu, D>,
) -> Result<Graph<D>, GraphError> {
    tracing::warn!(
        "CUDA graphs are unproven: their one run on a GPU (an H200, 2026-12-25) hung in the unit test (docs/GPU.md, \"CUDA graphs\")"
    );
    // The work queued so far runs outside the graph.
    Gpu::sync(device).map_err(|e| GraphError::Capture(format!("before the capture: {e:?}")))?;
    let client = CudaRuntime::client(device);
    let (tx, rx) = mpsc::channel();
    client.submit_on_server(move |server, stream| {
        let _ = tx.send(server.begin_capture(stream));
    });
    answer(&rx, "begin the capture")?;

    let mut recorder = Recorder { device: device.clone(), shapes: Vec::new() };
    let output = f(&mut recorder);

    // burn-fusion runs what it queued, then, on its thread and in order after that work, the
    // capture ends on this thread's stream.
    let stream = StreamId::current();
    let (tx, rx) = mpsc::channel();
    GlobalFusionClient::<FusionRuntime>::load(device).sync(move || {
        stream.executes(|| {
            client.submit_on_server(move |server, stream| {
                let _ = tx.send(server.end_capture(stream));
            })
        })
    });
    let graph = answer(&rx, "end the capture")?;
    let sizes = graph.input_sizes();
    let expected: Vec<usize> = recorder.shapes.iter().map(|s| s.iter().product::<usize>() * 4).collect();
    if sizes != expected {
        return Err(GraphError::Capture(format!(
            "the inputs' uploads hold {sizes:?} bytes, where their tensors have {expected:?}"
        )));
    }
    tracing::info!(nodes = graph.nodes, inputs = sizes.len(), "captured a CUDA graph");
    Ok(Graph {
        graph,
        shapes: recorder.shapes,
        output,
        device: device.clone(),
        thread: std::thread::current().id(),
    })
}

/// How long CubeCL's server thread may take to begin or end a capture.
const SERVER_ANSWER: std::time::Duration = std::time::Duration::from_secs(60);

/// The server thread's answer to `what`: on 2026-12-25 the CUDA test hung on an H200 at a
/// place not known, so a silent server thread is an error that says which step it was.
fn answer<T>(rx: &mpsc::Receiver<Result<T, String>>, what: &str) -> Result<T, GraphError> {
    match rx.recv_timeout(SERVER_ANSWER) {
        Ok(result) => result.map_err(GraphError::Capture),
        Err(e) => Err(GraphError::Capture(format!("CubeCL's server thread did not {what} ({e})"))),
    }
}

impl<const D: usize> Graph<D> {
    /// The operations the graph launches (kernels, copies and the library calls' nodes).
    pub fn nodes(&self) -> usize {
        self.graph.nodes
    }

    /// Launches the graph on `inputs` (in the order of [`Recorder::input`]) and reads its output.
    pub fn run(&mut self, inputs: &[TensorData]) -> Result<TensorData, GraphError> {
        if std::thread::current().id() != self.thread {
            return Err(GraphError::OtherThread);
        }
        if inputs.len() != self.shapes.len() {
            return Err(GraphError::InputCount { expected: self.shapes.len(), given: inputs.len() });
        }
        for (index, (data, shape)) in inputs.iter().zip(&self.shapes).enumerate() {
            if data.shape.as_slice() != shape.as_slice() {
                return Err(GraphError::InputShape {
                    index,
                    expected: shape.clone(),
                    given: data.shape.to_vec(),
                    dtype: data.dtype,
                });
            }
            // The last run read its output, so no launch reads these buffers now.
            let converted;
            let bytes = match data.dtype {
                DType::F32 => data.as_bytes(),
                _ => {
                    converted = data.clone().convert::<f32>();
                    converted.as_bytes()
                }
            };
            self.graph.input_mut(index).copy_from_slice(bytes);
        }
        let exec = self.graph.exec();
        CudaRuntime::client(&self.device)
            .submit_on_server(move |server, stream| server.launch_graph(exec, stream));
        self.output.clone().try_into_data().map_err(|e| GraphError::Read(format!("{e:?}")))
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tolerance};

    use super::*;

    /// A capture with an input, an upload of its own (a constant) and tensors made before it;
    /// replayed on two inputs, it gives what the same work gives op by op, and a tensor made
    /// after the capture keeps its values through the replays (the graph holds its memory).
    #[test]
    fn a_graph_replays_new_inputs_and_leaves_later_tensors_alone_on_cuda() {
        let device = CudaDevice::new(0);
        let w = Tensor::<Gpu, 2>::random([256, 256], Distribution::Normal(0.0, 0.1), &device);
        let work = |x: Tensor<Gpu, 2>| {
            let scale = Tensor::<Gpu, 1>::from_floats([0.5, 2.0], &device).reshape([2, 1]);
            ((x.matmul(w.clone()) * scale).tanh() + 1.0).sum_dim(1)
        };
        let data = |seed: u64| {
            TensorData::new(
                (0..512).map(|i| (i as f32 * 0.37 + seed as f32).sin()).collect::<Vec<f32>>(),
                [2, 256],
            )
        };
        // First uses (kernels compiled, cuBLAS's handle made) come before the capture.
        let _ = work(Tensor::from_data(data(0), &device)).into_data();
        // Progress on stderr (`--nocapture`): the first run on a GPU hung without saying where.
        eprintln!("capturing");
        let mut graph = capture(&device, |rec| work(rec.input::<2>(data(1)))).expect("captured");
        eprintln!("captured {} nodes", graph.nodes());
        assert!(graph.nodes() > 3, "{} nodes", graph.nodes());
        let later = Tensor::<Gpu, 2>::random([256, 256], Distribution::Normal(0.0, 1.0), &device);
        let before = later.to_data();
        let mut outputs = Vec::new();
        for seed in [2, 1, 2] {
            let got = graph.run(&[data(seed)]).expect("replayed");
            eprintln!("replayed on input {seed}");
            let want = work(Tensor::from_data(data(seed), &device)).into_data();
            got.assert_approx_eq::<f32>(&want, Tolerance::absolute(1e-4));
            outputs.push(got);
        }
        assert_ne!(outputs[0], outputs[1], "the input changed the output");
        assert_eq!(later.into_data(), before, "a replay wrote into a tensor made after the capture");
        let wrong = graph.run(&[TensorData::zeros::<f32, _>([3, 256])]);
        assert!(matches!(wrong, Err(GraphError::InputShape { index: 0, .. })), "{wrong:?}");
    }
}
