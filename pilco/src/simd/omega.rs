//! The moment-matching pair loop in one pass, in AVX-512 intrinsics.
//!
//! For an output pair `(a, b)` the general loop in `gp::moments` forms each
//! column `j` of `Ω = W ∘ Q` in several vectorised passes (the exponent, its
//! cross term one input dimension at a time, `exp`, the weights, the column
//! sum, the row sums) and then `Ω V` by a matrix product, and the last
//! `n mod 8` rows of every pass run scalar. At the valve's sizes (`n = 75`,
//! `D = 3`) those passes and tails cost about as much as the exponentials.
//! [`omega_columns`] does the same work in one pass over `Ω`, eight rows at
//! a time with the last rows as a masked vector, `Ω` itself never stored,
//! and skips the clamping and range selects of `exp` for vectors whose
//! lanes are all in range.
//!
//! Every value is computed by the same IEEE operations in the same order as
//! in the general loop: fused multiply-adds exactly where it has `mul_add`,
//! `exp` by the reduction and polynomial of [`crate::linalg::exp_fma`], each
//! column sum in `sum_lanes`' eight accumulators with the rows past the last
//! whole chunk added in order, `r` and `Ω V` summed over `j` in order as
//! `linalg::matmul_small`'s axpy form does. So the results are the same
//! bits as at the other vector widths; the tests compare the two paths.

use faer::{Mat, MatRef};

/// Rows per vector.
const LANES: usize = 8;

/// Input dimensions up to which the kernel applies (the pair loop's
/// fused-cross-term limit).
pub(crate) const MAX_D: usize = 8;

/// What [`omega_columns`] reads and fills, for one output pair.
pub(crate) struct OmegaColumns<'s> {
    /// `f_i` (n): the row part of the exponent.
    pub fi: &'s [f64],
    /// `g_j` (n): the column part of the exponent.
    pub gj: &'s [f64],
    /// `Zk = ζ K` (n x D): the cross term is `Σ_k Zk_ik ζ_jk`.
    pub zk: &'s Mat<f64>,
    /// The centred inputs `ζ` (n x D).
    pub zeta: MatRef<'s, f64>,
    /// `V` (n x D), read for `Ω V` when `need`.
    pub vm: &'s Mat<f64>,
    /// `β_a`, `β_b` (n).
    pub beta_a: &'s [f64],
    pub beta_b: &'s [f64],
    /// `K⁻¹` (n x n) for a diagonal pair: the weights are `β_a β_bᵀ - K⁻¹`.
    pub ik: Option<MatRef<'s, f64>>,
    /// Fill `r`, `cs` and `ov`.
    pub need: bool,
    /// Row sums of `Ω` (n, `need`).
    pub r: &'s mut [f64],
    /// Column sums of `Ω` (n, `need`).
    pub cs: &'s mut [f64],
    /// `Ω V` (n x D, `need`).
    pub ov: &'s mut Mat<f64>,
    /// Scratch of at least `16 n` entries (contents ignored).
    pub lanes: &'s mut [f64],
}

/// `Σ_ij ω_ij`, with `r`, `cs` and `ov` filled when `need`; `None` (and
/// nothing written) when this CPU has no AVX-512 (or the level is capped
/// by `PILCO_SIMD`) or the shapes are not the ones this kernel handles,
/// so that the caller runs the general loop.
pub(crate) fn omega_columns(p: OmegaColumns<'_>) -> Option<f64> {
    let n = p.fi.len();
    let d = p.zk.ncols();
    let shapes = (1..=MAX_D).contains(&d)
        && n > 0
        && p.lanes.len() >= 2 * LANES * n
        && p.gj.len() == n
        && p.zk.nrows() == n
        && p.zeta.nrows() == n
        && p.zeta.ncols() == d
        && p.beta_a.len() == n
        && p.beta_b.len() == n
        && p.ik.is_none_or(|ik| {
            ik.nrows() == n && ik.ncols() == n && (n == 1 || ik.row_stride() == 1)
        })
        && (!p.need
            || (p.vm.nrows() == n
                && p.vm.ncols() == d
                && p.r.len() == n
                && p.cs.len() == n
                && p.ov.nrows() == n
                && p.ov.ncols() == d));
    if !shapes {
        return None;
    }
    #[cfg(test)]
    if tests::GENERAL_LOOP_ONLY.with(|c| c.get()) {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if super::level() == super::Level::Avx512 {
            // SAFETY: the CPU has AVX-512 F/VL/DQ/BW/CD and AVX2/FMA
            // (`level()` detected them), and the shapes were checked above:
            // every load and store of the kernel stays inside the slices.
            #[allow(unsafe_code)]
            return Some(unsafe { avx512::omega_blocks(p) });
        }
    }
    None
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512 {
    use super::{OmegaColumns, LANES, MAX_D};
    use crate::linalg::{EXP_MAX_ARG, EXP_MIN_ARG};
    use std::arch::x86_64::*;

    /// [`crate::linalg::exp_fma`], eight lanes: the same clamp, reduction,
    /// degree-12 Horner chain and scaling, and the same results for
    /// underflow, overflow and NaN.
    #[inline(always)]
    unsafe fn exp8(x: __m512d) -> __m512d {
        const LOG2E: f64 = std::f64::consts::LOG2_E;
        const LN2_HI: f64 = 6.931_471_803_691_238e-1;
        const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
        const SHIFT: f64 = 6_755_399_441_055_744.0;
        // 709 log2(e) < 1022.9: n ≤ 1023 below this.
        const SAFE_MAX: f64 = 709.0;
        const C: [f64; 13] = [
            1.0 / 479_001_600.0,
            1.0 / 39_916_800.0,
            1.0 / 3_628_800.0,
            1.0 / 362_880.0,
            1.0 / 40_320.0,
            1.0 / 5_040.0,
            1.0 / 720.0,
            1.0 / 120.0,
            1.0 / 24.0,
            1.0 / 6.0,
            0.5,
            1.0,
            1.0,
        ];
        // Every lane in [EXP_MIN_ARG, SAFE_MAX] (the usual case: moment
        // matching's exponents are at most log σ_f² and rarely below -700):
        // the clamp is the identity and the scaling below cannot overflow
        // (n ≤ 1023), so the selects of exp_scale would all keep p 2^n.
        let in_range = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(x, _mm512_set1_pd(EXP_MIN_ARG))
            & _mm512_cmp_pd_mask::<_CMP_LE_OQ>(x, _mm512_set1_pd(SAFE_MAX));
        if in_range == 0xff {
            let t = _mm512_fmadd_pd(x, _mm512_set1_pd(LOG2E), _mm512_set1_pd(SHIFT));
            let n = _mm512_sub_pd(t, _mm512_set1_pd(SHIFT));
            let r = _mm512_fnmadd_pd(
                n,
                _mm512_set1_pd(LN2_LO),
                _mm512_fnmadd_pd(n, _mm512_set1_pd(LN2_HI), x),
            );
            let mut p = _mm512_set1_pd(C[0]);
            for &c in &C[1..] {
                p = _mm512_fmadd_pd(p, r, _mm512_set1_pd(c));
            }
            let ni = _mm512_sub_epi64(
                _mm512_castpd_si512(t),
                _mm512_set1_epi64(SHIFT.to_bits() as i64),
            );
            let scale = _mm512_castsi512_pd(_mm512_slli_epi64::<52>(_mm512_add_epi64(
                ni,
                _mm512_set1_epi64(1023),
            )));
            return _mm512_mul_pd(p, scale);
        }
        // clamp: for a NaN x the lanes below are garbage, replaced by x at
        // the end as exp_fma does.
        let xc = _mm512_min_pd(
            _mm512_max_pd(x, _mm512_set1_pd(EXP_MIN_ARG)),
            _mm512_set1_pd(EXP_MAX_ARG),
        );
        let t = _mm512_fmadd_pd(xc, _mm512_set1_pd(LOG2E), _mm512_set1_pd(SHIFT));
        let n = _mm512_sub_pd(t, _mm512_set1_pd(SHIFT));
        // (-n).mul_add(c, y) is -(n c) + y.
        let r = _mm512_fnmadd_pd(
            n,
            _mm512_set1_pd(LN2_LO),
            _mm512_fnmadd_pd(n, _mm512_set1_pd(LN2_HI), xc),
        );
        let mut p = _mm512_set1_pd(C[0]);
        for &c in &C[1..] {
            p = _mm512_fmadd_pd(p, r, _mm512_set1_pd(c));
        }
        // exp_scale: p 2^n, n from the low bits of t.
        let ni = _mm512_sub_epi64(
            _mm512_castpd_si512(t),
            _mm512_set1_epi64(SHIFT.to_bits() as i64),
        );
        let scale = _mm512_castsi512_pd(_mm512_slli_epi64::<52>(_mm512_add_epi64(
            ni,
            _mm512_set1_epi64(1023),
        )));
        let big = _mm512_cmpgt_epi64_mask(ni, _mm512_set1_epi64(1023));
        let v = _mm512_mask_blend_pd(
            big,
            _mm512_mul_pd(p, scale),
            _mm512_mul_pd(
                _mm512_set1_pd(f64::from_bits(2046_u64 << 52)),
                _mm512_mul_pd(_mm512_set1_pd(2.0), p),
            ),
        );
        let under = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(x, _mm512_set1_pd(EXP_MIN_ARG));
        let v = _mm512_mask_blend_pd(under, v, _mm512_setzero_pd());
        let over = _mm512_cmp_pd_mask::<_CMP_GT_OQ>(x, _mm512_set1_pd(EXP_MAX_ARG));
        let v = _mm512_mask_blend_pd(over, v, _mm512_set1_pd(f64::INFINITY));
        let nan = _mm512_cmp_pd_mask::<_CMP_UNORD_Q>(x, x);
        _mm512_mask_blend_pd(nan, v, x)
    }

    /// Rows `base..base + 8` of `ptr` (outside `mask`: zero, not read).
    #[inline(always)]
    unsafe fn ld(mask: __mmask8, ptr: *const f64, base: usize) -> __m512d {
        _mm512_maskz_loadu_pd(mask, ptr.add(base))
    }

    /// See [`super::omega_columns`]; the caller checked the shapes and the
    /// CPU features. Eight rows at a time (the last chunk masked), all
    /// columns for them: the rows' `f`, `Zk`, `β_a` and their sums `r` and
    /// `Ω V` stay in registers, each column's sum goes through its
    /// accumulator vector in `lanes`.
    #[target_feature(enable = "avx2,fma,avx512f,avx512vl,avx512dq,avx512bw,avx512cd")]
    pub(super) unsafe fn omega_blocks(p: OmegaColumns<'_>) -> f64 {
        let n = p.fi.len();
        let d = p.zk.ncols();
        let full = n / LANES * LANES;
        let rest = n - full;
        let tail: __mmask8 = ((1_u32 << rest) - 1) as __mmask8;
        let mut zkp = [std::ptr::null::<f64>(); MAX_D];
        let mut zeta_p = [std::ptr::null::<f64>(); MAX_D];
        let mut vm_p = [std::ptr::null::<f64>(); MAX_D];
        for k in 0..d {
            zkp[k] = p.zk.col_as_slice(k).as_ptr();
            zeta_p[k] = p.zeta.col(k).as_ptr();
            if p.need {
                vm_p[k] = p.vm.col_as_slice(k).as_ptr();
            }
        }
        let zeta_rs = p.zeta.row_stride();
        let OmegaColumns {
            fi,
            gj,
            beta_a,
            beta_b,
            ik,
            need,
            r,
            cs,
            ov,
            lanes,
            ..
        } = p;
        // Per column: the accumulator vector of its sum over the whole
        // chunks of eight rows, then the values of its last (partial) chunk.
        let (acc, tails) = lanes.split_at_mut(LANES * n);
        let (acc, tails) = (acc.as_mut_ptr(), tails.as_mut_ptr());
        let (ik_p, ik_cs) = ik.map_or((std::ptr::null(), 0), |m| (m.as_ptr(), m.col_stride()));
        let mut ovp = [std::ptr::null_mut::<f64>(); MAX_D];
        for (c, o) in ovp.iter_mut().enumerate().take(d) {
            if need {
                *o = ov.col_as_slice_mut(c).as_mut_ptr();
            }
        }
        let rp = r.as_mut_ptr();
        let mut base = 0;
        while base < n {
            let mask: __mmask8 = if base < full { 0xff } else { tail };
            let f = ld(mask, fi.as_ptr(), base);
            let ba = ld(mask, beta_a.as_ptr(), base);
            let mut zk = [_mm512_setzero_pd(); MAX_D];
            for k in 0..d {
                zk[k] = ld(mask, zkp[k], base);
            }
            let mut r_acc = _mm512_setzero_pd();
            let mut ov_acc = [_mm512_setzero_pd(); MAX_D];
            for j in 0..n {
                let mut x = _mm512_add_pd(f, _mm512_set1_pd(*gj.get_unchecked(j)));
                for k in 0..d {
                    let z = *zeta_p[k].offset(j as isize * zeta_rs);
                    x = _mm512_fmadd_pd(zk[k], _mm512_set1_pd(z), x);
                }
                let q = exp8(x);
                let mut w = _mm512_mul_pd(ba, _mm512_set1_pd(*beta_b.get_unchecked(j)));
                if !ik_p.is_null() {
                    let col = ik_p.offset(j as isize * ik_cs);
                    w = _mm512_sub_pd(w, ld(mask, col, base));
                }
                let x = _mm512_mul_pd(q, w);
                if mask != 0xff {
                    _mm512_storeu_pd(tails.add(LANES * j), x);
                } else {
                    // sum_lanes' accumulators start at 0.0 (0.0 + x, not x:
                    // the same bits for x = -0.0 too).
                    let a = acc.add(LANES * j);
                    let prev = if base == 0 {
                        _mm512_setzero_pd()
                    } else {
                        _mm512_loadu_pd(a)
                    };
                    _mm512_storeu_pd(a, _mm512_add_pd(prev, x));
                }
                if need {
                    r_acc = _mm512_add_pd(r_acc, x);
                    for c in 0..d {
                        let v = *vm_p[c].add(j);
                        ov_acc[c] = _mm512_add_pd(ov_acc[c], _mm512_mul_pd(x, _mm512_set1_pd(v)));
                    }
                }
            }
            if need {
                _mm512_mask_storeu_pd(rp.add(base), mask, r_acc);
                for c in 0..d {
                    _mm512_mask_storeu_pd(ovp[c].add(base), mask, ov_acc[c]);
                }
            }
            base += LANES;
        }
        let mut t = 0.0;
        for j in 0..n {
            let mut a = [0.0; LANES];
            if full > 0 {
                _mm512_storeu_pd(a.as_mut_ptr(), _mm512_loadu_pd(acc.add(LANES * j)));
            }
            let mut cj = ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
            for l in 0..rest {
                cj += *tails.add(LANES * j + l);
            }
            t += cj;
            if need {
                cs[j] = cj;
            }
        }
        t
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::linalg::exp_fma;
    use std::cell::Cell;

    thread_local! {
        /// Set by tests to make [`omega_columns`] decline, so that the
        /// caller runs the general loop on this thread.
        pub(crate) static GENERAL_LOOP_ONLY: Cell<bool> = const { Cell::new(false) };
    }

    /// The general loop's operations, scalar, in its order.
    fn reference(p: &OmegaColumns<'_>) -> (f64, Vec<f64>, Vec<f64>, Mat<f64>) {
        let n = p.fi.len();
        let d = p.zk.ncols();
        let mut omega = Mat::<f64>::zeros(n, n);
        let mut r = vec![0.0; n];
        let mut cs = vec![0.0; n];
        let mut t = 0.0;
        for j in 0..n {
            let mut col: Vec<f64> = p.fi.iter().map(|f| f + p.gj[j]).collect();
            for k in 0..d {
                for (i, c) in col.iter_mut().enumerate() {
                    *c = p.zk[(i, k)].mul_add(p.zeta[(j, k)], *c);
                }
            }
            for (i, c) in col.iter_mut().enumerate() {
                *c = exp_fma(*c);
                let k = p.ik.map_or(0.0, |ik| ik[(i, j)]);
                *c *= match p.ik {
                    Some(_) => p.beta_a[i] * p.beta_b[j] - k,
                    None => p.beta_a[i] * p.beta_b[j],
                };
                omega[(i, j)] = *c;
                r[i] += *c;
            }
            // sum_lanes
            let mut acc = [0.0; 8];
            let chunks = col.chunks_exact(8);
            let rest = chunks.remainder();
            for ch in chunks {
                for l in 0..8 {
                    acc[l] += ch[l];
                }
            }
            let mut cj =
                ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
            for v in rest {
                cj += v;
            }
            cs[j] = cj;
            t += cj;
        }
        let mut ov = Mat::<f64>::zeros(n, d);
        for c in 0..d {
            for j in 0..n {
                for i in 0..n {
                    ov[(i, c)] += omega[(i, j)] * p.vm[(j, c)];
                }
            }
        }
        (t, r, cs, ov)
    }

    #[test]
    fn the_kernel_gives_the_general_loops_bits() {
        if crate::simd::level() != crate::simd::Level::Avx512 {
            eprintln!("no AVX-512 here (or capped by PILCO_SIMD): kernel not run");
            return;
        }
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut unif = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for n in [1, 3, 7, 8, 9, 16, 23, 75] {
            for d in [1, 2, 3, 8] {
                for diag in [false, true] {
                    for need in [false, true] {
                        // Exponents around -5 ± 4, a few far outside exp's
                        // range and a NaN, to reach every branch of exp8.
                        let mut fi: Vec<f64> = (0..n).map(|_| -3.0 + 4.0 * unif()).collect();
                        let gj: Vec<f64> = (0..n).map(|_| -2.0 + 2.0 * unif()).collect();
                        if n > 5 {
                            fi[1] = -900.0;
                            fi[2] = 800.0;
                            fi[4] = f64::NAN;
                            fi[5] = 709.5;
                        }
                        let zk = Mat::from_fn(n, d, |_, _| unif());
                        let zeta = Mat::from_fn(n, d, |_, _| 2.0 * unif());
                        let vm = Mat::from_fn(n, d, |_, _| unif());
                        let beta_a: Vec<f64> = (0..n).map(|_| 3.0 * unif()).collect();
                        let beta_b: Vec<f64> = (0..n).map(|_| 3.0 * unif()).collect();
                        let ik =
                            Mat::from_fn(n, n, |i, j| unif() + if i == j { unif() } else { 0.0 });
                        let (mut r, mut cs) = (vec![7.0; n], vec![7.0; n]);
                        let mut ov = Mat::from_fn(n, d, |_, _| 7.0);
                        let mut lanes = vec![7.0; 16 * n];
                        let p = OmegaColumns {
                            fi: &fi,
                            gj: &gj,
                            zk: &zk,
                            zeta: zeta.as_ref(),
                            vm: &vm,
                            beta_a: &beta_a,
                            beta_b: &beta_b,
                            ik: diag.then(|| ik.as_ref()),
                            need,
                            r: &mut r,
                            cs: &mut cs,
                            ov: &mut ov,
                            lanes: &mut lanes,
                        };
                        let (t0, r0, cs0, ov0) = reference(&p);
                        let t = omega_columns(p).expect("AVX-512 kernel");
                        let case = format!("n {n}, D {d}, diagonal {diag}, need {need}");
                        assert_eq!(t.to_bits(), t0.to_bits(), "{case}: {t} vs {t0}");
                        if need {
                            for i in 0..n {
                                assert_eq!(r[i].to_bits(), r0[i].to_bits(), "{case}: r[{i}]");
                                assert_eq!(cs[i].to_bits(), cs0[i].to_bits(), "{case}: cs[{i}]");
                                for c in 0..d {
                                    assert_eq!(
                                        ov[(i, c)].to_bits(),
                                        ov0[(i, c)].to_bits(),
                                        "{case}: ov[({i}, {c})]"
                                    );
                                }
                            }
                        } else {
                            assert!(r.iter().chain(&cs).all(|v| *v == 7.0), "{case}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn shapes_it_does_not_handle_are_declined() {
        let fi = vec![0.0; 4];
        let zk = Mat::<f64>::zeros(4, 9);
        let zeta = Mat::<f64>::zeros(4, 9);
        let vm = Mat::<f64>::zeros(4, 9);
        let (mut r, mut cs) = (vec![0.0; 4], vec![0.0; 4]);
        let mut ov = Mat::<f64>::zeros(4, 9);
        let mut lanes = vec![0.0; 64];
        let p = OmegaColumns {
            fi: &fi,
            gj: &fi,
            zk: &zk,
            zeta: zeta.as_ref(),
            vm: &vm,
            beta_a: &fi,
            beta_b: &fi,
            ik: None,
            need: true,
            r: &mut r,
            cs: &mut cs,
            ov: &mut ov,
            lanes: &mut lanes,
        };
        assert!(omega_columns(p).is_none(), "D = 9 > MAX_D");
        let zk = Mat::<f64>::zeros(4, 2);
        let zeta = Mat::<f64>::zeros(4, 2);
        let mut short = vec![0.0; 63];
        let p = OmegaColumns {
            fi: &fi,
            gj: &fi,
            zk: &zk,
            zeta: zeta.as_ref(),
            vm: &zk,
            beta_a: &fi,
            beta_b: &fi,
            ik: None,
            need: false,
            r: &mut r,
            cs: &mut cs,
            ov: &mut ov,
            lanes: &mut short,
        };
        assert!(omega_columns(p).is_none(), "scratch shorter than 16 n");
    }
}
