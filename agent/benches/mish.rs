//! Mish on the update's activation sizes: the one-pass kernel (`fused::mish`) against libtorch's
//! composed ops and its own `mish`, forward alone (no gradients) and forward + backward.
//! `cargo bench -p fowm-agent --bench mish`

use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// Median ms of `f` over 15 runs after 3 warm-ups.
fn median_ms(mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut times: Vec<f64> = (0..15)
        .map(|_| {
            let started = Instant::now();
            f();
            started.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn composed(x: &Tensor) -> Tensor {
    x * x.clamp_max(20.0).exp().log1p().tanh()
}

/// One way of computing Mish.
type Activation = fn(&Tensor) -> Tensor;

fn main() {
    fowm_agent::keep_freed_memory();
    println!(
        "mish, float32, {} libtorch threads: median ms (speed-up of the one-pass kernel)",
        tch::get_num_threads()
    );
    for rows in [256i64, 1280, 5 * 1280] {
        let x = Tensor::randn([rows, 512], (Kind::Float, Device::Cpu)) * 2.0;
        let ways: [(&str, Activation); 3] = [
            ("one pass", |x| fowm_agent::kernels::mish(x).expect("a float32 CPU tensor")),
            ("composed", composed),
            ("aten mish", |x| x.mish()),
        ];
        let forward: Vec<f64> = ways
            .iter()
            .map(|(_, f)| {
                median_ms(|| {
                    let _ = tch::no_grad(|| f(&x));
                })
            })
            .collect();
        let backward: Vec<f64> = ways
            .iter()
            .map(|(_, f)| {
                median_ms(|| {
                    let leaf = x.detach().set_requires_grad(true);
                    (f(&leaf) * &x).sum(Kind::Float).backward();
                })
            })
            .collect();
        for (name, times) in [("forward", &forward), ("forward + backward", &backward)] {
            let cells: Vec<String> = ways
                .iter()
                .zip(times.iter())
                .map(|((way, _), ms)| format!("{way} {ms:.3}"))
                .collect();
            println!(
                "[{rows:5}, 512] {name:18} {}   ({:.2}x composed, {:.2}x aten)",
                cells.join(", "),
                times[1] / times[0],
                times[2] / times[0]
            );
        }
    }
}
