//! Runtime dispatch of the hot loops to the widest vector instruction set
//! the CPU has.
//!
//! `pulp::Arch` (as this crate builds `pulp`, without its `x86-v4`
//! feature) stops at AVX2. Enabling that feature would also switch faer's
//! own kernels, whose blocking and summation order depend on the vector
//! width, and so change the GP training results. The loops dispatched here
//! are plain scalar Rust that the compiler vectorises (`#[inline(always)]`
//! bodies inlined into a `#[target_feature]` function): vectorising never
//! reorders floating-point operations, so the results are bit for bit the
//! same at every width, only faster. `PILCO_SIMD=avx2` or `PILCO_SIMD=none`
//! in the environment caps the width (to compare, or to profile under
//! tools that lack AVX-512, such as valgrind).
//!
//! One loop is written in intrinsics instead: `simd::omega`, moment matching's
//! pair pass at small input dimension, with AVX-512 masked loads for the
//! rows the compiler would leave scalar. It performs the same operations in
//! the same order as the plain loop it replaces, so it keeps the same bits.

pub(crate) mod omega;

use std::sync::OnceLock;

/// The instruction-set levels [`dispatch`] chooses from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// The build's baseline (SSE2 on x86-64).
    Baseline,
    /// AVX2 with FMA (x86-64-v3).
    Avx2,
    /// AVX-512 F/VL/DQ/BW/CD on top of AVX2 (x86-64-v4).
    Avx512,
}

/// The level [`dispatch`] runs at on this machine (detected once).
pub fn level() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(detect)
}

fn detect() -> Level {
    let cap = match std::env::var("PILCO_SIMD").ok().as_deref() {
        Some("none") | Some("baseline") => Level::Baseline,
        Some("avx2") => Level::Avx2,
        _ => Level::Avx512,
    };
    #[cfg(target_arch = "x86_64")]
    {
        let v3 = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && std::arch::is_x86_feature_detected!("bmi1")
            && std::arch::is_x86_feature_detected!("bmi2")
            && std::arch::is_x86_feature_detected!("lzcnt")
            && std::arch::is_x86_feature_detected!("popcnt")
            && std::arch::is_x86_feature_detected!("f16c");
        let v4 = v3
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512cd");
        let found = if v4 {
            Level::Avx512
        } else if v3 {
            Level::Avx2
        } else {
            Level::Baseline
        };
        min_level(found, cap)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = cap;
        Level::Baseline
    }
}

fn min_level(a: Level, b: Level) -> Level {
    let rank = |l: Level| match l {
        Level::Baseline => 0,
        Level::Avx2 => 1,
        Level::Avx512 => 2,
    };
    if rank(a) <= rank(b) {
        a
    } else {
        b
    }
}

/// A loop body to compile per instruction set: `run` must be
/// `#[inline(always)]` (and so must what it calls in its hot loops), or it
/// is compiled once for the baseline.
pub trait Kernel {
    /// What the body returns.
    type Output;
    /// The body.
    fn run(self) -> Self::Output;
}

/// Runs `k` compiled for the CPU's widest instruction set ([`level`]).
#[inline(always)]
#[allow(unsafe_code)]
pub fn dispatch<K: Kernel>(k: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        match level() {
            // SAFETY: `level` returns these only after detecting every
            // feature the functions enable.
            Level::Avx512 => return unsafe { run_v4(k) },
            Level::Avx2 => return unsafe { run_v3(k) },
            Level::Baseline => {}
        }
    }
    k.run()
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt,f16c")]
unsafe fn run_v3<K: Kernel>(k: K) -> K::Output {
    k.run()
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[target_feature(
    enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt,f16c,avx512f,avx512vl,avx512dq,avx512bw,avx512cd"
)]
unsafe fn run_v4<K: Kernel>(k: K) -> K::Output {
    k.run()
}

#[cfg(test)]
mod tests {
    use super::*;

    struct SumOfExp<'a>(&'a [f64]);

    impl Kernel for SumOfExp<'_> {
        type Output = f64;
        #[inline(always)]
        fn run(self) -> f64 {
            let mut acc = [0.0_f64; 8];
            for c in self.0.chunks_exact(8) {
                for k in 0..8 {
                    acc[k] += crate::linalg::exp_fma(c[k]).mul_add(c[k], 0.5);
                }
            }
            acc.iter().sum()
        }
    }

    #[test]
    fn every_level_gives_the_same_bits() {
        let xs: Vec<f64> = (0..4096).map(|i| (i as f64 * 0.37).sin() * 5.0).collect();
        let dispatched = dispatch(SumOfExp(&xs));
        let baseline = SumOfExp(&xs).run();
        assert_eq!(dispatched.to_bits(), baseline.to_bits(), "{:?}", level());
    }
}
