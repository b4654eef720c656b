//! Data parallelism over several devices with burn's collective all-reduce.
//!
//! One [`Trainer`] replica per device, each on its own shard of the batch. After the backward
//! pass the replicas average their gradients (`burn::collective`, mean all-reduce), then clip
//! and take the Adam step on the same numbers, so they stay identical without ever copying
//! weights; replica 0's model is the one to save, in the single-device checkpoint format.
//!
//! Rules: the effective batch is the sum of the shards. Gradients are means over the
//! effective batch, so the learning rate is the single-device rate for that batch (no
//! rescaling). Batch norm (the experts' first layers) uses each shard's own statistics, as in
//! PyTorch's DDP without SyncBatchNorm. Each replica draws its own diffusion noise and
//! timesteps (seeded `seed + replica`).

use burn::collective::{CollectiveConfig, CollectiveError, PeerId, ReduceOperation};
use burn::module::AutodiffModule;
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;

use crate::simulator::{Batch, Simulator};
use crate::training::{OptimConfig, StepLosses, Trainer};

pub struct DataParallel<B: AutodiffBackend> {
    pub replicas: Vec<Trainer<B>>,
    devices: Vec<B::Device>,
}

impl<B: AutodiffBackend> DataParallel<B>
where
    Trainer<B>: Send,
    B::Device: Send + Sync,
{
    /// Replicas of `model` (same weights and parameter ids) on `devices`, registered as the
    /// peers of one collective.
    ///
    /// Only one `DataParallel` may be alive in a process: it resets burn's collective.
    pub fn new(
        model: Simulator<B>,
        cfg: OptimConfig,
        seed: u64,
        devices: Vec<B::Device>,
    ) -> Result<Self, CollectiveError> {
        assert!(!devices.is_empty(), "data parallelism needs at least one device");
        burn::collective::reset_collective::<B::InnerBackend>();
        let first = Trainer::new(model, cfg.clone(), seed);
        let weights = first.model.valid();
        let mut replicas = vec![first];
        for (i, d) in devices.iter().enumerate().skip(1) {
            let replica = Simulator::<B>::from_inner(weights.clone()).fork(d);
            replicas.push(Trainer::new(replica, cfg.clone(), seed + i as u64));
        }
        let config = CollectiveConfig::default().with_num_devices(devices.len());
        std::thread::scope(|s| {
            let handles: Vec<_> = devices
                .iter()
                .enumerate()
                .map(|(i, d)| {
                    let config = config.clone();
                    s.spawn(move || {
                        burn::collective::register::<B::InnerBackend>(PeerId::from(i), d.clone(), config)
                    })
                })
                .collect();
            handles.into_iter().try_for_each(|h| h.join().expect("a registering thread panicked"))
        })?;
        Ok(Self { replicas, devices })
    }

    pub fn devices(&self) -> &[B::Device] {
        &self.devices
    }

    /// One step: replica `i` trains on `shard(i, device_i)`, in its own thread; the
    /// gradients are averaged across replicas before clipping and the update. Returns each
    /// replica's losses (on its shard; the gradient norm is the shared one).
    pub fn step(
        &mut self,
        shard: impl Fn(usize, &B::Device) -> Batch<B> + Sync,
    ) -> Result<Vec<StepLosses>, CollectiveError> {
        let shard = &shard;
        std::thread::scope(|s| {
            let handles: Vec<_> = self
                .replicas
                .iter_mut()
                .zip(&self.devices)
                .enumerate()
                .map(|(i, (trainer, device))| {
                    s.spawn(move || {
                        let batch = shard(i, device);
                        trainer.step_reduced(&batch, |grads| mean_over_replicas::<B>(i, grads))
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("a replica's thread panicked")).collect()
        })
    }

    /// Each replica's gradients of `loss(i, model_i)`, averaged across replicas: what
    /// [`DataParallel::step`] updates with, without updating.
    pub fn gradients(
        &self,
        loss: impl Fn(usize, &Simulator<B>) -> Tensor<B, 1> + Sync,
    ) -> Result<Vec<GradientsParams>, CollectiveError> {
        let loss = &loss;
        std::thread::scope(|s| {
            let handles: Vec<_> = self
                .replicas
                .iter()
                .enumerate()
                .map(|(i, trainer)| {
                    s.spawn(move || {
                        let grads =
                            GradientsParams::from_grads(loss(i, &trainer.model).backward(), &trainer.model);
                        mean_over_replicas::<B>(i, grads)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("a replica's thread panicked")).collect()
        })
    }

    /// Leaves the collective; the replicas stay usable on their own.
    pub fn finish(self) -> Result<Vec<Trainer<B>>, CollectiveError> {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..self.replicas.len())
                .map(|i| {
                    s.spawn(move || burn::collective::finish_collective::<B::InnerBackend>(PeerId::from(i)))
                })
                .collect();
            handles.into_iter().try_for_each(|h| h.join().expect("a finishing thread panicked"))
        })?;
        Ok(self.replicas)
    }
}

/// The all-reduce of replica `i`'s gradients: the mean over replicas.
fn mean_over_replicas<B: AutodiffBackend>(
    i: usize,
    grads: GradientsParams,
) -> Result<GradientsParams, CollectiveError> {
    grads.all_reduce::<B::InnerBackend>(PeerId::from(i), ReduceOperation::Mean)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use crate::config::SimulatorConfig;
    use crate::diffusion::Noise;
    use crate::training::tests::relative_difference;
    use burn::backend::Autodiff;

    type AB = Autodiff<TestBackend>;

    fn reversed(x: &Batch<AB>) -> Batch<AB> {
        let flip5 = |t: Tensor<AB, 5>| t.flip([0]);
        Batch {
            frames: flip5(x.frames.clone()),
            signals: x.signals.iter().map(|s| s.clone().flip([0])).collect(),
            present: x.present.clone().flip([0]),
        }
    }

    #[test]
    fn two_replicas_give_the_gradients_of_one_device_on_the_concatenated_batch() {
        let device = Default::default();
        let mut cfg = SimulatorConfig::preset("tiny").unwrap();
        // Dropout masks depend on the batch shape; the check is about the all-reduce.
        cfg.expert.dropout = 0.0;
        cfg.unet.dropout = 0.0;
        let dp = DataParallel::<AB>::new(cfg.init(&device), OptimConfig::default(), 0, vec![device, device])
            .unwrap();
        let schedule = dp.replicas[0].schedule.clone();
        // Shard B holds shard A's clips in reverse order, so the experts' batch norm has the same
        // statistics on each shard as on the whole batch; their timesteps and noise differ.
        let a = Batch::<AB>::random(&cfg, 2, &device);
        let b = reversed(&a);
        let (ts_a, ts_b) = ([100, 700], [300, 900]);
        let eps_shape = [2, cfg.horizon, 3, cfg.image_size, cfg.image_size];
        let reduced = dp
            .gradients(|i, model| {
                let mut noise = Noise::new(5);
                if i == 1 {
                    let _ = noise.normal::<AB, 5>(eps_shape, &device);
                }
                let (batch, ts) = if i == 0 { (&a, &ts_a) } else { (&b, &ts_b) };
                model.loss_at(batch, &schedule, &mut noise, ts).total
            })
            .unwrap();
        let model = &dp.replicas[0].model;
        let full = model
            .loss_at(
                &Batch::cat(&[a.clone(), b.clone()]),
                &schedule,
                &mut Noise::new(5),
                &[100, 700, 300, 900],
            )
            .total;
        let single = GradientsParams::from_grads(full.backward(), model);
        for (i, g) in reduced.iter().enumerate() {
            let (rel, count) = relative_difference(model, &single, g);
            eprintln!("replica {i}: {count} gradients, ‖mean − whole‖/‖whole‖ = {rel:e}");
            assert!(count > 50, "replica {i}: only {count} gradients compared");
            assert!(rel < 1e-4, "replica {i}: the averaged gradient is {rel} off the whole batch's");
        }
        // One shard's own gradient is not the whole batch's: the comparison can fail.
        let own = GradientsParams::from_grads(
            model.loss_at(&a, &schedule, &mut Noise::new(5), &ts_a).total.backward(),
            model,
        );
        let (rel, _) = relative_difference(model, &single, &own);
        eprintln!("one shard alone: {rel:e}");
        assert!(rel > 1e-2, "one shard's gradient already equals the whole batch's ({rel})");
        dp.finish().unwrap();
    }
}
