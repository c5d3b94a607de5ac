//! Seeded draws from libtorch's random generator, one at a time per process.
//!
//! libtorch has one global CPU generator per process: dropout, `randn` and parameter
//! initialization all draw from it. A run repeats (and resumes bit for bit) only if nothing
//! else draws between its seeding and its draws, so two trainings in one process (threads of a
//! test binary, a host program training several policies) must take turns. The trainer's
//! seeded draws (initialization, each step's dropout), the export's verification windows and
//! the tests that share a process with trainings go through [`with_seed`], which holds one
//! process-wide lock while it seeds and draws. A draw outside it can still land between
//! another thread's seeding and draws.

use std::sync::{Mutex, PoisonError};

static GENERATOR: Mutex<()> = Mutex::new(());

/// Seeds libtorch's global generator with `seed` and runs `draw` while no other caller of
/// this function can seed or draw. `draw` must not call `with_seed` itself (it would wait on
/// itself).
pub fn with_seed<T>(seed: u64, draw: impl FnOnce() -> T) -> T {
    // A panic in another thread's draw leaves the generator in a state its next seeding resets.
    let _turn = GENERATOR.lock().unwrap_or_else(PoisonError::into_inner);
    tch::manual_seed(seed as i64);
    draw()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

    fn draws(seed: u64) -> Vec<f32> {
        with_seed(seed, || {
            let t = Tensor::randn([64], (Kind::Float, Device::Cpu));
            Vec::<f32>::try_from(t).unwrap()
        })
    }

    /// Threads that seed and draw concurrently each get their seed's draws.
    #[test]
    fn concurrent_seeded_draws_repeat() {
        let alone: Vec<Vec<f32>> = (0..4).map(draws).collect();
        let together: Vec<Vec<Vec<f32>>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..4u64)
                .map(|seed| s.spawn(move || (0..200).map(|_| draws(seed)).collect::<Vec<_>>()))
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (seed, runs) in together.iter().enumerate() {
            assert!(runs.iter().all(|r| r == &alone[seed]), "seed {seed}");
        }
        assert_ne!(alone[0], alone[1]);
    }
}
