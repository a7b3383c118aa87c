//! Torch has one random generator per process. A seed and the draws that follow it (a network's
//! initial weights) give the same numbers only if no other thread seeds or draws in between, as
//! the library's own tests do when they run in parallel. Every seeding and every network
//! construction takes this lock; it is re-entrant within a thread, so a seeded section may build
//! networks.

use std::cell::Cell;
use std::sync::{Mutex, MutexGuard};

static GENERATOR: Mutex<()> = Mutex::new(());

thread_local! {
    static HELD_HERE: Cell<bool> = const { Cell::new(false) };
}

/// Sole use of torch's generator until dropped (nested calls on the holding thread pass through).
pub struct Exclusive {
    guard: Option<MutexGuard<'static, ()>>,
}

/// Waits for sole use of torch's generator.
pub fn exclusive() -> Exclusive {
    if HELD_HERE.get() {
        return Exclusive { guard: None };
    }
    // A panic while held poisons nothing that matters: the generator has no invariant to break.
    let guard = GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
    HELD_HERE.set(true);
    Exclusive { guard: Some(guard) }
}

/// Sole use of torch's generator, seeded with `seed`; keep it while drawing.
pub fn seeded(seed: u64) -> Exclusive {
    let held = exclusive();
    tch::manual_seed(seed as i64);
    held
}

impl Drop for Exclusive {
    fn drop(&mut self) {
        if self.guard.take().is_some() {
            HELD_HERE.set(false);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

    fn draw() -> Vec<f32> {
        let t = Tensor::rand([16], (Kind::Float, Device::Cpu));
        Vec::<f32>::try_from(&t).unwrap()
    }

    #[test]
    fn a_seeded_section_draws_the_same_while_other_threads_draw_and_seed() {
        let expected = {
            let _rng = seeded(7);
            draw()
        };
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let noise = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut n = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let _rng = seeded(n);
                    let _ = draw();
                    n += 1;
                }
            })
        };
        for _ in 0..200 {
            let _rng = seeded(7);
            let nested = exclusive();
            let got = draw();
            drop(nested);
            assert_eq!(got, expected);
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        noise.join().unwrap();
    }
}
