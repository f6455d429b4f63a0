//! The moment-matching pair loop in one pass, in AVX-512 intrinsics.
//!
//! For an output pair `(a, b)` the general loop in `gp::moments` forms each
//! column `j` of `Ω = W ∘ Q` in several vectorised passes (the exponent, its
//! cross term one input dimension at a time, `exp`, the weights, the column
//! sum, the row sums, `Ω V`), and the last `n mod 8` rows of every pass run
//! scalar. At the valve's sizes (`n = 75`, `D = 3`) those passes and tails
//! cost about as much as the exponentials. [`omega_columns`] does the same
//! work in one pass over `Ω`, eight rows at a time with the last rows as a
//! masked vector, `Ω` itself never stored, and skips the clamping and range
//! selects of `exp` for vectors whose lanes are all in range. For a pair
//! `(a, a)` both form only the upper triangle of the symmetric `Ω` (the
//! diagonal halved), about half the exponentials.
//!
//! Every value is computed by the same IEEE operations in the same order as
//! in the general loop: fused multiply-adds exactly where it has `mul_add`,
//! `exp` by the reduction and polynomial of [`crate::linalg::exp_fma`], each
//! column sum in `sum_lanes`' eight accumulators with the rows past the last
//! whole chunk added in order, `r` and `Ω V` summed over `j` in order. So
//! the results are the same bits as at the other vector widths; the tests
//! compare the two paths.

use faer::{Mat, MatRef};

/// Rows per vector.
const LANES: usize = 8;

/// Input dimensions up to which the kernel applies (the pair loop's
/// fused-cross-term limit).
pub(crate) const MAX_D: usize = 8;

/// The scratch [`OmegaColumns::lanes`] needs for `n` rows: per column an
/// accumulator vector and the last partial chunk, and a zero column.
pub(crate) const fn scratch_len(n: usize) -> usize {
    (2 * LANES + 1) * n
}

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
    /// A pair `(a, a)`: `Ω` is symmetric, and only its upper triangle
    /// `T` (`i ≤ j`, the diagonal halved, so that `Ω = T + Tᵀ`) is
    /// formed; `r`, `cs`, `ov` and the total are then those of `T`.
    pub sym: bool,
    /// Fill `r`, `cs` and `ov`.
    pub need: bool,
    /// Row sums of `Ω` (n, `need`).
    pub r: &'s mut [f64],
    /// Column sums of `Ω` (n, `need`).
    pub cs: &'s mut [f64],
    /// `Ω V` (n x D, `need`), each entry a chain of fused multiply-adds
    /// over `j` in order from 0.
    pub ov: &'s mut Mat<f64>,
    /// Scratch of at least [`scratch_len`]`(n)` entries (contents ignored).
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
        && p.lanes.len() >= scratch_len(n)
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
    use crate::linalg::{EXP_LN2_HI, EXP_LN2_LO, EXP_MAX_ARG, EXP_MIN_ARG, EXP_POLY, EXP_SHIFT};
    use std::arch::x86_64::*;

    /// `t = x log2(e) + shift` and the polynomial `p ≈ exp(x - n ln 2)` of
    /// [`crate::linalg::exp_fma`], eight lanes, for `x` already in range.
    #[inline(always)]
    unsafe fn reduce8(x: __m512d) -> (__m512d, __m512d) {
        let t = _mm512_fmadd_pd(
            x,
            _mm512_set1_pd(std::f64::consts::LOG2_E),
            _mm512_set1_pd(EXP_SHIFT),
        );
        let n = _mm512_sub_pd(t, _mm512_set1_pd(EXP_SHIFT));
        // (-n).mul_add(c, y) is -(n c) + y.
        let r = _mm512_fnmadd_pd(
            n,
            _mm512_set1_pd(EXP_LN2_LO),
            _mm512_fnmadd_pd(n, _mm512_set1_pd(EXP_LN2_HI), x),
        );
        let mut p = _mm512_set1_pd(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            p = _mm512_fmadd_pd(p, r, _mm512_set1_pd(c));
        }
        (t, p)
    }

    /// 709 log2(e) < 1022.9: n ≤ 1023 below this.
    const SAFE_MAX: f64 = 709.0;

    /// The lanes in [EXP_MIN_ARG, SAFE_MAX] (the usual case: moment
    /// matching's exponents are at most log σ_f² and rarely below -700),
    /// where the clamp is the identity and the scaling cannot overflow
    /// (n ≤ 1023), so the selects of exp_scale would all keep p 2^n.
    #[inline(always)]
    unsafe fn in_range8(x: __m512d) -> __mmask8 {
        _mm512_cmp_pd_mask::<_CMP_GE_OQ>(x, _mm512_set1_pd(EXP_MIN_ARG))
            & _mm512_cmp_pd_mask::<_CMP_LE_OQ>(x, _mm512_set1_pd(SAFE_MAX))
    }

    /// [`exp8`] for `x` with every lane in range ([`in_range8`]).
    #[inline(always)]
    unsafe fn exp8_in_range(x: __m512d) -> __m512d {
        let (t, p) = reduce8(x);
        // n + 1023 = bits(t) - bits(SHIFT) + 1023, in one wrapping add.
        let biased = _mm512_add_epi64(
            _mm512_castpd_si512(t),
            _mm512_set1_epi64(1023_i64.wrapping_sub(EXP_SHIFT.to_bits() as i64)),
        );
        let scale = _mm512_castsi512_pd(_mm512_slli_epi64::<52>(biased));
        _mm512_mul_pd(p, scale)
    }

    /// [`crate::linalg::exp_fma`], eight lanes: the same clamp, reduction,
    /// degree-12 Horner chain and scaling, and the same results for
    /// underflow, overflow and NaN.
    #[inline(always)]
    unsafe fn exp8(x: __m512d) -> __m512d {
        if in_range8(x) == 0xff {
            return exp8_in_range(x);
        }
        // clamp: for a NaN x the lanes below are garbage, replaced by x at
        // the end as exp_fma does.
        let xc = _mm512_min_pd(
            _mm512_max_pd(x, _mm512_set1_pd(EXP_MIN_ARG)),
            _mm512_set1_pd(EXP_MAX_ARG),
        );
        let (t, p) = reduce8(xc);
        // exp_scale: p 2^n, n from the low bits of t.
        let ni = _mm512_sub_epi64(
            _mm512_castpd_si512(t),
            _mm512_set1_epi64(EXP_SHIFT.to_bits() as i64),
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

    /// Where one call's operands live (raw: the kernel reads them by
    /// offsets the caller's shape checks bound).
    struct Ptrs<const D: usize> {
        n: usize,
        fi: *const f64,
        gj: *const f64,
        ba: *const f64,
        bb: *const f64,
        zk: [*const f64; D],
        zeta: [*const f64; D],
        zeta_rs: isize,
        vm: [*const f64; D],
        /// `K⁻¹`, or one column of zeros with column stride 0 for the
        /// pairs without it (`w - 0.0` is `w`, bit for bit).
        ik: *const f64,
        ik_cs: isize,
        r: *mut f64,
        ov: [*mut f64; D],
        acc: *mut f64,
        tails: *mut f64,
    }

    /// How a row block meets a column's sum: the first whole chunk of eight
    /// rows starts it, the next whole chunks add to it, a partial last
    /// chunk is kept apart (its rows are added in order at the end).
    const FIRST: u8 = 0;
    const NEXT: u8 = 1;
    const PARTIAL: u8 = 2;

    /// One block of eight rows (those in `mask`) starting at row `base`,
    /// with its row operands `f_i`, `β_ai` and `Zk_i·` in registers.
    struct Rows<const D: usize> {
        mask: __mmask8,
        base: usize,
        f: __m512d,
        ba: __m512d,
        zk: [__m512d; D],
    }

    /// `ω` for column `j` of the row block `rows`, halved in lane `half`
    /// (none: `half == 0`), stored to that column's sum.
    #[inline(always)]
    unsafe fn omega_at<const D: usize, const ACC: u8>(
        p: &Ptrs<D>,
        rows: &Rows<D>,
        half: __mmask8,
        j: usize,
    ) -> __m512d {
        let q = exp8(exponent_at(p, rows, j));
        weigh_at::<D, ACC>(p, rows, half, j, q)
    }

    /// The exponent `f_i + g_j + Σ_k Zk_ik ζ_jk` of column `j`.
    #[inline(always)]
    unsafe fn exponent_at<const D: usize>(p: &Ptrs<D>, rows: &Rows<D>, j: usize) -> __m512d {
        let mut x = _mm512_add_pd(rows.f, _mm512_set1_pd(*p.gj.add(j)));
        for k in 0..D {
            let z = *p.zeta[k].offset(j as isize * p.zeta_rs);
            x = _mm512_fmadd_pd(rows.zk[k], _mm512_set1_pd(z), x);
        }
        x
    }

    /// `Q` of columns `j..j + 4`: their exponents, one range test for the
    /// four, then the exponentials (independent, in flight together).
    #[inline(always)]
    unsafe fn q4<const D: usize>(p: &Ptrs<D>, rows: &Rows<D>, j: usize) -> [__m512d; 4] {
        let x = [
            exponent_at(p, rows, j),
            exponent_at(p, rows, j + 1),
            exponent_at(p, rows, j + 2),
            exponent_at(p, rows, j + 3),
        ];
        // (No closures here: they would not inherit the caller's target
        // features, and the intrinsics in them would become calls.)
        if in_range8(x[0]) & in_range8(x[1]) & in_range8(x[2]) & in_range8(x[3]) == 0xff {
            [
                exp8_in_range(x[0]),
                exp8_in_range(x[1]),
                exp8_in_range(x[2]),
                exp8_in_range(x[3]),
            ]
        } else {
            [exp8(x[0]), exp8(x[1]), exp8(x[2]), exp8(x[3])]
        }
    }

    /// `ω = Q (β_a β_bj - K⁻¹_j)` of column `j` of the row block `rows` from
    /// its `Q`, halved in lane `half`, stored to the column's sum.
    #[inline(always)]
    unsafe fn weigh_at<const D: usize, const ACC: u8>(
        p: &Ptrs<D>,
        rows: &Rows<D>,
        half: __mmask8,
        j: usize,
        q: __m512d,
    ) -> __m512d {
        let w = _mm512_mul_pd(rows.ba, _mm512_set1_pd(*p.bb.add(j)));
        let w = _mm512_sub_pd(
            w,
            ld(rows.mask, p.ik.offset(j as isize * p.ik_cs), rows.base),
        );
        let x = _mm512_mul_pd(q, w);
        let x = _mm512_mask_mul_pd(x, half, x, _mm512_set1_pd(0.5));
        let a = p.acc.add(LANES * j);
        match ACC {
            // sum_lanes' accumulators start at 0.0 (0.0 + x, not x: the same
            // bits for x = -0.0 too).
            FIRST => _mm512_storeu_pd(a, _mm512_add_pd(_mm512_setzero_pd(), x)),
            NEXT => _mm512_storeu_pd(a, _mm512_add_pd(_mm512_loadu_pd(a), x)),
            _ => _mm512_storeu_pd(p.tails.add(LANES * j), x),
        }
        x
    }

    /// `r += ω`, `Ω V += ω v_j` (fused) for the block's rows in `rows`
    /// (the others keep their sums).
    #[inline(always)]
    unsafe fn add_row_sums<const D: usize>(
        p: &Ptrs<D>,
        r_acc: &mut __m512d,
        ov_acc: &mut [__m512d; D],
        rows: __mmask8,
        j: usize,
        x: __m512d,
    ) {
        *r_acc = _mm512_mask_add_pd(*r_acc, rows, *r_acc, x);
        for c in 0..D {
            let v = _mm512_set1_pd(*p.vm[c].add(j));
            ov_acc[c] = _mm512_mask3_fmadd_pd(x, v, ov_acc[c], rows);
        }
    }

    /// The rows `base..base + 8` (within `mask`) against the columns: all of
    /// them, or for `SYM` the columns `j ≥ base` and in the block's own
    /// eight columns only the rows `i ≤ j`. `ACC` is how the columns whose
    /// chunk of rows here is whole meet their sums.
    #[inline(always)]
    unsafe fn row_block<const D: usize, const NEED: bool, const SYM: bool, const ACC: u8>(
        p: &Ptrs<D>,
        mask: __mmask8,
        base: usize,
    ) {
        let f = ld(mask, p.fi, base);
        let ba = ld(mask, p.ba, base);
        let mut zk = [_mm512_setzero_pd(); D];
        for k in 0..D {
            zk[k] = ld(mask, p.zk[k], base);
        }
        let rows = Rows {
            mask,
            base,
            f,
            ba,
            zk,
        };
        let mut r_acc = _mm512_setzero_pd();
        let mut ov_acc = [_mm512_setzero_pd(); D];
        let mut j = 0;
        if SYM {
            // The block's own columns: row base + l against column base + l'
            // for l ≤ l', the diagonal halved. Column base + l' has l' + 1
            // rows here, a whole chunk only for l' = 7. Four columns per
            // pass as below, then two and one at the end of a partial block.
            let rows_of = |l: usize| mask & (((1_u32 << (l + 1)) - 1) as __mmask8);
            let half_of = |l: usize| (1_u32 << l) as __mmask8;
            j = base;
            let end = p.n.min(base + LANES);
            while j + 4 <= end {
                let l = j - base;
                let q = q4(p, &rows, j);
                for (c, qc) in q.into_iter().enumerate() {
                    let lc = l + c;
                    let w = if lc + 1 == LANES {
                        weigh_at::<D, ACC>(p, &rows, half_of(lc), j + c, qc)
                    } else {
                        weigh_at::<D, PARTIAL>(p, &rows, half_of(lc), j + c, qc)
                    };
                    if NEED {
                        add_row_sums(p, &mut r_acc, &mut ov_acc, rows_of(lc), j + c, w);
                    }
                }
                j += 4;
            }
            while j + 2 <= end {
                let l = j - base;
                let x0 = omega_at::<D, PARTIAL>(p, &rows, half_of(l), j);
                let x1 = if l + 2 == LANES {
                    omega_at::<D, ACC>(p, &rows, half_of(l + 1), j + 1)
                } else {
                    omega_at::<D, PARTIAL>(p, &rows, half_of(l + 1), j + 1)
                };
                if NEED {
                    add_row_sums(p, &mut r_acc, &mut ov_acc, rows_of(l), j, x0);
                    add_row_sums(p, &mut r_acc, &mut ov_acc, rows_of(l + 1), j + 1, x1);
                }
                j += 2;
            }
            if j < end {
                // Only in a partial last block (LANES is even): l + 1 < LANES.
                let l = j - base;
                let x0 = omega_at::<D, PARTIAL>(p, &rows, half_of(l), j);
                if NEED {
                    add_row_sums(p, &mut r_acc, &mut ov_acc, rows_of(l), j, x0);
                }
                j += 1;
            }
        }
        // Four columns per pass (independent exponentials in flight, one
        // range test for the four), their row sums added in column order.
        while j + 4 <= p.n {
            let q = q4(p, &rows, j);
            for (c, qc) in q.into_iter().enumerate() {
                let w = weigh_at::<D, ACC>(p, &rows, 0, j + c, qc);
                if NEED {
                    add_row_sums(p, &mut r_acc, &mut ov_acc, 0xff, j + c, w);
                }
            }
            j += 4;
        }
        while j + 2 <= p.n {
            let x0 = omega_at::<D, ACC>(p, &rows, 0, j);
            let x1 = omega_at::<D, ACC>(p, &rows, 0, j + 1);
            if NEED {
                add_row_sums(p, &mut r_acc, &mut ov_acc, 0xff, j, x0);
                add_row_sums(p, &mut r_acc, &mut ov_acc, 0xff, j + 1, x1);
            }
            j += 2;
        }
        if j < p.n {
            let x0 = omega_at::<D, ACC>(p, &rows, 0, j);
            if NEED {
                add_row_sums(p, &mut r_acc, &mut ov_acc, 0xff, j, x0);
            }
        }
        if NEED {
            _mm512_mask_storeu_pd(p.r.add(base), mask, r_acc);
            for c in 0..D {
                _mm512_mask_storeu_pd(p.ov[c].add(base), mask, ov_acc[c]);
            }
        }
    }

    /// All row blocks, then the column sums and their total.
    #[inline(always)]
    unsafe fn blocks<const D: usize, const NEED: bool, const SYM: bool>(
        p: &Ptrs<D>,
        cs: &mut [f64],
    ) -> f64 {
        let n = p.n;
        let full = n / LANES * LANES;
        let rest = n - full;
        let mut base = 0;
        while base < full {
            if base == 0 {
                row_block::<D, NEED, SYM, FIRST>(p, 0xff, base);
            } else {
                row_block::<D, NEED, SYM, NEXT>(p, 0xff, base);
            }
            base += LANES;
        }
        if rest > 0 {
            let tail = ((1_u32 << rest) - 1) as __mmask8;
            row_block::<D, NEED, SYM, PARTIAL>(p, tail, full);
        }
        // Each column's sum: its accumulator's lanes combined as sum_lanes
        // does, then its tail's rows in order. Eight columns at a time, one
        // column per lane (gathered across the columns' vectors), then the
        // last n mod 8 columns one by one.
        let mut t = 0.0;
        let mut sums = [0.0; LANES];
        let cols = _mm512_setr_epi64(0, 8, 16, 24, 32, 40, 48, 56);
        let zero = _mm512_setzero_pd();
        let mut j0 = 0;
        while j0 + LANES <= n {
            // Columns with a whole chunk (len ≥ 8), and with a tail row l.
            // For SYM column j0 + c has len j0 + c + 1, so a tail of c + 1
            // rows for c < 7 and none for c = 7.
            let whole: __mmask8 = if SYM && j0 == 0 { 0x80 } else { 0xff };
            let a = p.acc.add(LANES * j0);
            let mut v = [zero; LANES];
            for (k, vk) in v.iter_mut().enumerate() {
                *vk = _mm512_mask_i64gather_pd::<8>(zero, whole, cols, a.add(k));
            }
            let mut sum = _mm512_add_pd(
                _mm512_add_pd(_mm512_add_pd(v[0], v[4]), _mm512_add_pd(v[1], v[5])),
                _mm512_add_pd(_mm512_add_pd(v[2], v[6]), _mm512_add_pd(v[3], v[7])),
            );
            for l in 0..LANES - 1 {
                let with_row: __mmask8 = if SYM {
                    ((0x7f_u32 >> l) << l) as __mmask8
                } else if l < rest {
                    0xff
                } else {
                    0
                };
                if with_row != 0 {
                    let tl = p.tails.add(LANES * j0 + l);
                    let u = _mm512_mask_i64gather_pd::<8>(zero, with_row, cols, tl);
                    sum = _mm512_mask_add_pd(sum, with_row, sum, u);
                }
            }
            _mm512_storeu_pd(sums.as_mut_ptr(), sum);
            for (c, cj) in sums.iter().enumerate() {
                t += cj;
                if NEED {
                    cs[j0 + c] = *cj;
                }
            }
            j0 += LANES;
        }
        for j in j0..n {
            // Column j's rows: all n, or for SYM the j + 1 of the triangle;
            // their whole chunks went through the accumulator, the rest to
            // the tail.
            let len = if SYM { j + 1 } else { n };
            let mut a = [0.0; LANES];
            if len >= LANES {
                _mm512_storeu_pd(a.as_mut_ptr(), _mm512_loadu_pd(p.acc.add(LANES * j)));
            }
            let mut cj = ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
            for l in 0..len % LANES {
                cj += *p.tails.add(LANES * j + l);
            }
            t += cj;
            if NEED {
                cs[j] = cj;
            }
        }
        t
    }

    /// [`blocks`] for `D` inputs (loops over `D` unrolled, the rows'
    /// operands in registers).
    #[target_feature(enable = "avx2,fma,avx512f,avx512vl,avx512dq,avx512bw,avx512cd")]
    unsafe fn omega_d<const D: usize>(p: OmegaColumns<'_>) -> f64 {
        let n = p.fi.len();
        let OmegaColumns {
            fi,
            gj,
            zk,
            zeta,
            vm,
            beta_a,
            beta_b,
            ik,
            sym,
            need,
            r,
            cs,
            ov,
            lanes,
        } = p;
        // Per column: the accumulator vector of its sum over the whole
        // chunks of eight rows, then the values of its last (partial) chunk;
        // after them, n zeros standing in for K⁻¹'s column when there is none.
        let (acc, rest) = lanes.split_at_mut(LANES * n);
        let (tails, zeros) = rest.split_at_mut(LANES * n);
        let (ik_p, ik_cs) = match ik {
            Some(m) => (m.as_ptr(), m.col_stride()),
            None => {
                zeros[..n].fill(0.0);
                (zeros.as_ptr(), 0)
            }
        };
        let mut ptrs = Ptrs::<D> {
            n,
            fi: fi.as_ptr(),
            gj: gj.as_ptr(),
            ba: beta_a.as_ptr(),
            bb: beta_b.as_ptr(),
            zk: [std::ptr::null(); D],
            zeta: [std::ptr::null(); D],
            zeta_rs: zeta.row_stride(),
            vm: [std::ptr::null(); D],
            ik: ik_p,
            ik_cs,
            r: r.as_mut_ptr(),
            ov: [std::ptr::null_mut(); D],
            acc: acc.as_mut_ptr(),
            tails: tails.as_mut_ptr(),
        };
        for k in 0..D {
            ptrs.zk[k] = zk.col_as_slice(k).as_ptr();
            ptrs.zeta[k] = zeta.col(k).as_ptr();
            if need {
                ptrs.vm[k] = vm.col_as_slice(k).as_ptr();
                ptrs.ov[k] = ov.col_as_slice_mut(k).as_mut_ptr();
            }
        }
        match (need, sym) {
            (true, false) => blocks::<D, true, false>(&ptrs, cs),
            (false, false) => blocks::<D, false, false>(&ptrs, cs),
            (true, true) => blocks::<D, true, true>(&ptrs, cs),
            (false, true) => blocks::<D, false, true>(&ptrs, cs),
        }
    }

    /// See [`super::omega_columns`]; the caller checked the shapes and the
    /// CPU features. Eight rows at a time (the last chunk masked), all
    /// columns for them: the rows' `f`, `Zk`, `β_a` and their sums `r` and
    /// `Ω V` stay in registers, each column's sum goes through its
    /// accumulator vector in `lanes`.
    pub(super) unsafe fn omega_blocks(p: OmegaColumns<'_>) -> f64 {
        match p.zk.ncols() {
            1 => omega_d::<1>(p),
            2 => omega_d::<2>(p),
            3 => omega_d::<3>(p),
            4 => omega_d::<4>(p),
            5 => omega_d::<5>(p),
            6 => omega_d::<6>(p),
            7 => omega_d::<7>(p),
            _ => omega_d::<MAX_D>(p),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::gp::moments::sum_lanes;
    use crate::linalg::exp_fma;
    use std::cell::Cell;

    thread_local! {
        /// Set by tests to make [`omega_columns`] decline, so that the
        /// caller runs the general loop on this thread.
        pub(crate) static GENERAL_LOOP_ONLY: Cell<bool> = const { Cell::new(false) };
    }

    /// The general loop's operations, scalar, in its order: column `j`
    /// over its rows (all, or `i ≤ j` with the diagonal halved for `sym`),
    /// `r` and `Ω V` accumulated as the columns come.
    fn reference(p: &OmegaColumns<'_>) -> (f64, Vec<f64>, Vec<f64>, Mat<f64>) {
        let n = p.fi.len();
        let d = p.zk.ncols();
        let mut r = vec![0.0; n];
        let mut cs = vec![0.0; n];
        let mut ov = Mat::<f64>::zeros(n, d);
        let mut t = 0.0;
        for j in 0..n {
            let len = if p.sym { j + 1 } else { n };
            let mut col: Vec<f64> = p.fi[..len].iter().map(|f| f + p.gj[j]).collect();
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
            }
            if p.sym {
                col[j] *= 0.5;
            }
            for (i, c) in col.iter().enumerate() {
                r[i] += *c;
                for k in 0..d {
                    ov[(i, k)] = c.mul_add(p.vm[(j, k)], ov[(i, k)]);
                }
            }
            let cj = sum_lanes(&col);
            cs[j] = cj;
            t += cj;
        }
        (t, r, cs, ov)
    }

    #[test]
    fn the_kernel_gives_the_general_loops_bits() {
        if crate::simd::level() != crate::simd::Level::Avx512 {
            eprintln!("no AVX-512 here (or capped by PILCO_SIMD): kernel not run");
            return;
        }
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x9e37_79b9_7f4a_7c15_u64);
        let mut unif = move || rng.gen_range(-0.5_f64..0.5);
        for n in [1, 3, 7, 8, 9, 15, 16, 17, 23, 75, 130] {
            for d in [1, 2, 3, 8] {
                for (diag, sym) in [(false, false), (true, false), (false, true), (true, true)] {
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
                        let mut lanes = vec![7.0; scratch_len(n)];
                        let p = OmegaColumns {
                            fi: &fi,
                            gj: &gj,
                            zk: &zk,
                            zeta: zeta.as_ref(),
                            vm: &vm,
                            beta_a: &beta_a,
                            beta_b: &beta_b,
                            ik: diag.then(|| ik.as_ref()),
                            sym,
                            need,
                            r: &mut r,
                            cs: &mut cs,
                            ov: &mut ov,
                            lanes: &mut lanes,
                        };
                        let (t0, r0, cs0, ov0) = reference(&p);
                        let t = omega_columns(p).expect("AVX-512 kernel");
                        let case =
                            format!("n {n}, D {d}, K⁻¹ {diag}, symmetric {sym}, need {need}");
                        // The same bits, or both NaN: which NaN a sum of
                        // two NaNs gives depends on the operand order,
                        // which Rust leaves to the compiler.
                        let same =
                            |a: f64, b: f64| a.to_bits() == b.to_bits() || a.is_nan() && b.is_nan();
                        assert!(same(t, t0), "{case}: {t} vs {t0}");
                        if need {
                            for i in 0..n {
                                assert!(same(r[i], r0[i]), "{case}: r[{i}] {} vs {}", r[i], r0[i]);
                                assert!(
                                    same(cs[i], cs0[i]),
                                    "{case}: cs[{i}] {} vs {}",
                                    cs[i],
                                    cs0[i]
                                );
                                for c in 0..d {
                                    assert!(
                                        same(ov[(i, c)], ov0[(i, c)]),
                                        "{case}: ov[({i}, {c})] {} vs {}",
                                        ov[(i, c)],
                                        ov0[(i, c)]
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
        let mut lanes = vec![0.0; scratch_len(4)];
        let p = OmegaColumns {
            fi: &fi,
            gj: &fi,
            zk: &zk,
            zeta: zeta.as_ref(),
            vm: &vm,
            beta_a: &fi,
            beta_b: &fi,
            ik: None,
            sym: false,
            need: true,
            r: &mut r,
            cs: &mut cs,
            ov: &mut ov,
            lanes: &mut lanes,
        };
        assert!(omega_columns(p).is_none(), "D = 9 > MAX_D");
        let zk = Mat::<f64>::zeros(4, 2);
        let zeta = Mat::<f64>::zeros(4, 2);
        let mut short = vec![0.0; scratch_len(4) - 1];
        let p = OmegaColumns {
            fi: &fi,
            gj: &fi,
            zk: &zk,
            zeta: zeta.as_ref(),
            vm: &zk,
            beta_a: &fi,
            beta_b: &fi,
            ik: None,
            sym: true,
            need: false,
            r: &mut r,
            cs: &mut cs,
            ov: &mut ov,
            lanes: &mut short,
        };
        assert!(
            omega_columns(p).is_none(),
            "scratch shorter than scratch_len(n)"
        );
    }
}
