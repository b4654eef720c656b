//! Training: Adam (lr 1e-4, betas 0.9 / 0.99), global-norm gradient clipping, an exponential
//! moving average of the weights (0.995 every 10 steps), modality dropout, and one step of
//! `L = 10 L_VDM + 1 L_SSL + 0.1 L_NORM`. Data loading and logging live in the services.

use std::collections::HashMap;

use burn::module::{AutodiffModule, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{Adam, AdamConfig, GradientsAccumulator, GradientsParams, Optimizer};
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::diffusion::{Noise, Schedule};
use crate::simulator::{Batch, Losses, Simulator};

/// Optimisation settings; a key left out of a configuration file keeps its default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    pub learning_rate: f64,
    pub beta1: f32,
    pub beta2: f32,
    pub epsilon: f32,
    /// Largest global gradient norm; larger gradients are scaled down.
    pub grad_clip: f32,
    /// The EMA's largest decay. It warms up by `ema_pytorch`'s formula (which the official code
    /// uses), `min(ema_decay, 1 − (1 + k)^(−2/3))`, with `k` counting EMA updates, not steps as
    /// there: the decay reaches 0.995 after about 2,800 updates, so a short run's EMA follows
    /// its recent weights.
    pub ema_decay: f64,
    pub ema_every: usize,
    /// Steps during which the EMA simply copies the weights.
    pub ema_after: usize,
    /// Chance that a modality is hidden from a training clip (mmsim's addition: it teaches the
    /// masked fusion to cope with the missing sensors the pipeline must survive).
    pub modality_dropout: f64,
    /// Chance that every modality is hidden (the no-action case).
    pub all_dropout: f64,
    /// Gradient accumulation: the batch goes through the model this many clips at a time, for
    /// the gradient of its mean loss in a micro-batch's memory. Batch statistics (the experts'
    /// batch norm, the condition tokens' mean and scale) then come from each micro-batch.
    pub micro_batch: Option<usize>,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            learning_rate: 1e-4,
            beta1: 0.9,
            beta2: 0.99,
            epsilon: 1e-8,
            grad_clip: 1.0,
            ema_decay: 0.995,
            ema_every: 10,
            ema_after: 100,
            modality_dropout: 0.15,
            all_dropout: 0.05,
            micro_batch: None,
        }
    }
}

/// Float parameters of a module by dotted path, flattened to rank 1.
struct Collect<B: Backend> {
    path: Vec<String>,
    out: HashMap<String, Tensor<B, 1>>,
}

impl<B: Backend> ModuleVisitor<B> for Collect<B> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let t = param.val();
        let n = t.shape().num_elements();
        self.out.insert(self.path.join("."), t.reshape([n]));
    }
}

/// `ema ← decay · ema + (1 − decay) · online`, matched by path.
struct Blend<B: Backend> {
    path: Vec<String>,
    online: HashMap<String, Tensor<B, 1>>,
    decay: f64,
}

impl<B: Backend> ModuleMapper<B> for Blend<B> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let key = self.path.join(".");
        let (id, old, mapper) = param.consume();
        let new = match self.online.get(&key) {
            Some(o) => {
                let shape = old.dims();
                old.mul_scalar(self.decay) + o.clone().reshape(shape).mul_scalar(1.0 - self.decay)
            }
            None => old,
        };
        Param::from_mapped_value(id, new.detach(), mapper)
    }
}

/// Blends `online` into `ema` (both on the same backend).
pub fn ema_update<B: Backend, M: Module<B>>(ema: M, online: &M, decay: f64) -> M {
    let mut c = Collect { path: Vec::new(), out: HashMap::new() };
    online.visit(&mut c);
    ema.map(&mut Blend { path: Vec::new(), online: c.out, decay })
}

/// Marks every float parameter as trainable.
struct RequireGrad;

impl<B: Backend> ModuleMapper<B> for RequireGrad {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        param.set_require_grad(true)
    }
}

/// A simulator ready to train: every parameter trainable but the frozen frame encoder's.
pub fn trainable<B: AutodiffBackend>(model: Simulator<B>) -> Simulator<B> {
    let mut model = model.map(&mut RequireGrad);
    model.frame_encoder = model.frame_encoder.no_grad();
    model
}

/// Sums `|g|²` of every parameter's gradient.
struct GradNorm<'g, B: AutodiffBackend> {
    grads: &'g GradientsParams,
    sum: Option<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for GradNorm<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(g) = self.grads.get::<B::InnerBackend, D>(param.id) {
            let s = g.square().sum();
            self.sum = Some(match self.sum.take() {
                Some(acc) => acc + s,
                None => s,
            });
        }
    }
}

/// Scales every gradient by a factor.
struct GradScale<'g, B: AutodiffBackend> {
    grads: &'g mut GradientsParams,
    factor: f32,
    ids: Vec<ParamId>,
    _b: std::marker::PhantomData<B>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for GradScale<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(g) = self.grads.remove::<B::InnerBackend, D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.factor));
            self.ids.push(param.id);
        }
    }
}

/// Clips the global gradient norm to `max_norm` (as `torch.nn.utils.clip_grad_norm_` does; burn's
/// own clipping is per parameter). Returns the norm before clipping.
pub fn clip_grad_norm<B: AutodiffBackend, M: AutodiffModule<B>>(
    grads: &mut GradientsParams,
    model: &M,
    max_norm: f32,
) -> f32 {
    let mut n = GradNorm::<B> { grads, sum: None };
    model.visit(&mut n);
    let norm = n.sum.map(|s| s.into_scalar().elem::<f32>().sqrt()).unwrap_or(0.0);
    if norm > max_norm && norm.is_finite() {
        let mut s = GradScale::<B> {
            grads,
            factor: max_norm / (norm + 1e-6),
            ids: Vec::new(),
            _b: Default::default(),
        };
        model.visit(&mut s);
    }
    norm
}

/// The loss values of one step, on the host.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StepLosses {
    pub total: f32,
    pub vdm: f32,
    pub ssl: f32,
    pub norm: f32,
    pub align: f32,
    pub grad_norm: f32,
}

/// Trains a simulator on the autodiff backend `B`.
pub struct Trainer<B: AutodiffBackend> {
    pub model: Simulator<B>,
    pub ema: Simulator<B::InnerBackend>,
    pub optim: OptimizerAdaptor<Adam, Simulator<B>, B>,
    pub cfg: OptimConfig,
    pub schedule: Schedule,
    pub step: usize,
    /// EMA updates made so far.
    pub ema_updates: usize,
    seed: u64,
    noise: Noise,
    rng: ChaCha8Rng,
}

/// The seed of a run's random streams from step `step` on: the run's own seed at step 0, so a
/// resumed run draws new noise, timesteps and masks instead of replaying those of its first steps.
pub fn seed_at(seed: u64, step: usize) -> u64 {
    seed ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

impl<B: AutodiffBackend> Trainer<B> {
    pub fn new(model: Simulator<B>, cfg: OptimConfig, seed: u64) -> Self {
        // Initialise every parameter once, so the EMA copy shares values and ids.
        let device = model.devices().first().cloned().expect("a device");
        let model = trainable(model.fork(&device));
        let ema = model.valid();
        let optim = AdamConfig::new()
            .with_beta_1(cfg.beta1)
            .with_beta_2(cfg.beta2)
            .with_epsilon(cfg.epsilon)
            .init::<B, Simulator<B>>();
        let schedule = Schedule::cosine(model.config.diffusion.timesteps);
        Self {
            model,
            ema,
            optim,
            cfg,
            schedule,
            step: 0,
            ema_updates: 0,
            seed,
            noise: Noise::new(seed),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xd20),
        }
    }

    /// Continues a run saved at `step` after `ema_updates` EMA updates (its weights and
    /// optimizer state restored by the caller), with random streams seeded for that step.
    pub fn resume_at(&mut self, step: usize, ema_updates: usize) {
        let seed = seed_at(self.seed, step);
        (self.step, self.ema_updates) = (step, ema_updates);
        self.noise = Noise::new(seed);
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0xd20);
    }

    /// The modalities shown to each clip of a batch: all hidden at `all_dropout`, else each
    /// hidden at `modality_dropout`.
    pub fn dropout_mask(&mut self, batch: usize) -> Vec<Vec<bool>> {
        let m = self.model.config.modalities.len();
        (0..batch)
            .map(|_| {
                if self.rng.random_bool(self.cfg.all_dropout) {
                    return vec![false; m];
                }
                (0..m).map(|_| !self.rng.random_bool(self.cfg.modality_dropout)).collect()
            })
            .collect()
    }

    /// One optimisation step on `batch`.
    pub fn step(&mut self, batch: &Batch<B>) -> StepLosses {
        self.step_reduced(batch, Ok::<_, std::convert::Infallible>).unwrap_or_else(|never| match never {})
    }

    /// One step whose gradients go through `reduce` (data parallelism's all-reduce, see
    /// [`crate::parallel`]) before clipping and the update.
    pub fn step_reduced<E>(
        &mut self,
        batch: &Batch<B>,
        reduce: impl FnOnce(GradientsParams) -> Result<GradientsParams, E>,
    ) -> Result<StepLosses, E> {
        let (grads, losses) = self.gradients(batch);
        let mut grads = reduce(grads)?;
        let grad_norm = clip_grad_norm::<B, _>(&mut grads, &self.model, self.cfg.grad_clip);
        let model = self.model.clone();
        self.model = self.optim.step(self.cfg.learning_rate, model, grads);
        self.step += 1;
        if self.step <= self.cfg.ema_after {
            self.ema = self.model.valid();
        } else if self.step.is_multiple_of(self.cfg.ema_every) {
            self.ema_updates += 1;
            let warm = 1.0 - (1.0 + self.ema_updates as f64).powf(-2.0 / 3.0);
            self.ema = ema_update(self.ema.clone(), &self.model.valid(), warm.clamp(0.0, self.cfg.ema_decay));
        }
        Ok(StepLosses { grad_norm, ..losses })
    }

    /// The gradients of the batch's mean loss over micro-batches of `cfg.micro_batch` clips.
    fn gradients(&mut self, batch: &Batch<B>) -> (GradientsParams, StepLosses) {
        let micro = self.cfg.micro_batch.unwrap_or(usize::MAX);
        let (model, schedule, noise) = (&self.model, &self.schedule, &mut self.noise);
        accumulate_gradients(model, batch, micro, |part| model.loss(part, schedule, noise))
    }

    /// The EMA model's loss on `batch` at the timesteps `ts`, without a step (for validation),
    /// with noise drawn from `seed` so repeated validations are comparable.
    pub fn evaluate(&self, batch: &Batch<B::InnerBackend>, ts: &[i64], seed: u64) -> StepLosses {
        let l = self.ema.loss_at(batch, &self.schedule, &mut Noise::new(seed), ts);
        let v = |t: Tensor<B::InnerBackend, 1>| t.into_scalar().elem::<f32>();
        StepLosses {
            total: v(l.total),
            vdm: v(l.vdm),
            ssl: v(l.ssl),
            norm: v(l.norm),
            align: v(l.align),
            grad_norm: 0.0,
        }
    }
}

/// The gradients of `loss`'s mean over `batch`, taken `micro` clips at a time (each part's
/// mean weighted by its share of the batch), and the weighted losses. The losses stay on the
/// device until the last part is done: reading them per part would make the host wait for
/// each part's kernels before it queues the next part's.
pub fn accumulate_gradients<B: AutodiffBackend>(
    model: &Simulator<B>,
    batch: &Batch<B>,
    micro: usize,
    mut loss: impl FnMut(&Batch<B>) -> Losses<B>,
) -> (GradientsParams, StepLosses) {
    let n = batch.len();
    let micro = micro.clamp(1, n);
    let mut sum = GradientsAccumulator::<Simulator<B>>::new();
    let mut values: Option<Tensor<B::InnerBackend, 1>> = None;
    for start in (0..n).step_by(micro) {
        let part = batch.slice(start..(start + micro).min(n));
        let share = part.len() as f32 / n as f32;
        let l = loss(&part);
        let total = if share < 1.0 { l.total.clone().mul_scalar(share) } else { l.total.clone() };
        sum.accumulate(model, GradientsParams::from_grads(total.backward(), model));
        let part_values =
            Tensor::cat([l.total, l.vdm, l.ssl, l.norm, l.align].map(|t| t.inner()).to_vec(), 0)
                .mul_scalar(share);
        values = Some(match values.take() {
            Some(acc) => acc + part_values,
            None => part_values,
        });
    }
    let v =
        values.expect("a batch has at least one clip").into_data().convert::<f32>().to_vec::<f32>().unwrap();
    let losses = StepLosses { total: v[0], vdm: v[1], ssl: v[2], norm: v[3], align: v[4], grad_norm: 0.0 };
    (sum.grads(), losses)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::TestBackend;
    use crate::config::SimulatorConfig;
    use burn::backend::Autodiff;

    type AB = Autodiff<TestBackend>;

    fn batch<Bk: Backend>(cfg: &SimulatorConfig, b: usize, device: &Device<Bk>) -> Batch<Bk> {
        Bk::seed(device, 11);
        Batch::random(cfg, b, device)
    }

    /// `‖a − b‖ / ‖a‖` over every parameter's gradient, and how many were compared.
    pub(crate) fn relative_difference(
        model: &Simulator<AB>,
        a: &GradientsParams,
        b: &GradientsParams,
    ) -> (f64, usize) {
        struct Compare<'a> {
            a: &'a GradientsParams,
            b: &'a GradientsParams,
            diff2: f64,
            norm2: f64,
            count: usize,
        }
        impl ModuleVisitor<AB> for Compare<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<AB, D>>) {
                let (Some(x), Some(y)) =
                    (self.a.get::<TestBackend, D>(param.id), self.b.get::<TestBackend, D>(param.id))
                else {
                    return;
                };
                self.norm2 += x.clone().square().sum().into_scalar().elem::<f64>();
                self.diff2 += (x - y).square().sum().into_scalar().elem::<f64>();
                self.count += 1;
            }
        }
        let mut c = Compare { a, b, diff2: 0.0, norm2: 0.0, count: 0 };
        model.visit(&mut c);
        ((c.diff2 / c.norm2).sqrt(), c.count)
    }

    #[test]
    fn micro_batches_give_the_gradient_of_the_whole_batch() {
        let device = Default::default();
        let mut cfg = SimulatorConfig::preset("tiny").unwrap();
        cfg.expert.dropout = 0.0;
        cfg.unet.dropout = 0.0;
        let model = trainable(cfg.init::<AB>(&device));
        let schedule = Schedule::cosine(cfg.diffusion.timesteps);
        // The same two clips twice, so each micro-batch of two has the whole batch's batch-norm
        // statistics; their timesteps differ, and the micro-batches draw the whole batch's
        // noise in two halves.
        let a = batch::<AB>(&cfg, 2, &device);
        let whole = Batch::cat(&[a.clone(), a]);
        let ts = [100, 700, 300, 900];
        let whole_losses = model.loss_at(&whole, &schedule, &mut Noise::new(5), &ts);
        let want = [&whole_losses.total, &whole_losses.vdm, &whole_losses.ssl, &whole_losses.norm]
            .map(|t| t.clone().into_scalar().elem::<f32>());
        let single = GradientsParams::from_grads(whole_losses.total.backward(), &model);
        let mut noise = Noise::new(5);
        let mut part = 0;
        let (micro, losses) = accumulate_gradients(&model, &whole, 2, |clips| {
            part += 1;
            model.loss_at(clips, &schedule, &mut noise, &ts[2 * part - 2..2 * part])
        });
        assert_eq!(part, 2);
        let (rel, count) = relative_difference(&model, &single, &micro);
        assert!(count > 50, "only {count} gradients compared");
        assert!(rel < 1e-4, "the accumulated gradient is {rel} off the whole batch's");
        let got = [losses.total, losses.vdm, losses.ssl, losses.norm];
        for (name, (g, w)) in ["total", "vdm", "ssl", "norm"].iter().zip(got.iter().zip(want)) {
            assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "{name}: micro-batches {g}, whole batch {w}");
        }
        // One micro-batch alone is not the whole: the comparison can fail.
        let (first, _) = accumulate_gradients(&model, &whole.slice(0..2), 2, |clips| {
            model.loss_at(clips, &schedule, &mut Noise::new(5), &ts[0..2])
        });
        let (rel, _) = relative_difference(&model, &single, &first);
        assert!(rel > 1e-2, "one micro-batch already gives the whole batch's gradient ({rel})");
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let cfg = SimulatorConfig::preset("tiny").unwrap();
        let device = Default::default();
        let model = cfg.init::<AB>(&device).fork(&device);
        let b = batch::<AB>(&cfg, 2, &device);
        let loss = model.loss(&b, &Schedule::cosine(1000), &mut Noise::new(1));
        let mut grads = GradientsParams::from_grads((loss.total * 1000.0).backward(), &model);
        let before = clip_grad_norm::<AB, _>(&mut grads, &model, 0.5);
        assert!(before > 0.5, "a large loss has a large gradient ({before})");
        let after = clip_grad_norm::<AB, _>(&mut grads, &model, 0.5);
        assert!((after - 0.5).abs() < 1e-3, "after clipping the norm is 0.5, got {after}");
    }

    #[test]
    fn ema_moves_towards_the_online_weights() {
        let cfg = SimulatorConfig::preset("tiny").unwrap();
        let d = Default::default();
        let a = cfg.init::<TestBackend>(&d).fork(&d);
        let b = cfg.init::<TestBackend>(&d).fork(&d);
        let w = |m: &Simulator<TestBackend>| m.unet.conv_in.weight.val();
        let blended = ema_update(a.clone(), &b, 0.9);
        let want = w(&a) * 0.9 + w(&b) * 0.1;
        assert!((w(&blended) - want).abs().max().into_scalar() < 1e-6);
    }
}
