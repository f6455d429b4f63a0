//! The [`Propagator`]: one step of the state distribution through the
//! controller and the dynamics model, and the objective `J(θ)` with its
//! gradient by the forward chain rule.

use faer::{ColRef, Mat, MatRef};

use super::checks::{check_gradient, check_objective, check_state, expected_cost};
use super::joint::{local_seed, next_state, Block, BlockJac, Joint, ParamJac};
use super::plant::PlantStructure;
use super::{Dynamics, PropagateError};
use crate::controller::Controller;
use crate::cost::{Cost, CostMoments};
use crate::gp::GaussianInput;
use crate::linalg::vec_index;

/// Derivatives of a state distribution `N(m, S)` (dimension `D`) with
/// respect to `K` parameters.
#[derive(Debug, Clone)]
pub struct StateTangent {
    /// `dm/dθ`, `D x K`.
    pub dm: Mat<f64>,
    /// `d vec(S)/dθ`, `D² x K`, rows `(a, b)` and `(b, a)` equal.
    pub ds: Mat<f64>,
}

impl StateTangent {
    /// Zero derivatives of a `D`-dimensional state with respect to `K` parameters.
    pub fn zeros(d: usize, k: usize) -> Self {
        Self {
            dm: Mat::zeros(d, k),
            ds: Mat::zeros(d * d, k),
        }
    }
}

/// PILCO's one-step Jacobians (`propagated.m`), all symmetrised: rows over
/// `vec(S_{t+1})` and columns over `vec(S_t)`.
#[derive(Debug, Clone)]
pub struct StepJacobians {
    /// `dm_{t+1}/dm_t`, `D x D`.
    pub dm_dm: Mat<f64>,
    /// `dm_{t+1}/dS_t`, `D x D²`.
    pub dm_ds: Mat<f64>,
    /// `dS_{t+1}/dm_t`, `D² x D`.
    pub ds_dm: Mat<f64>,
    /// `dS_{t+1}/dS_t`, `D² x D²`.
    pub ds_ds: Mat<f64>,
    /// `dm_{t+1}/dθ` (direct, at fixed `m_t`, `S_t`), `D x P`.
    pub dm_dp: Mat<f64>,
    /// `dS_{t+1}/dθ` (direct), `D² x P`.
    pub ds_dp: Mat<f64>,
}

/// The next-state distribution of one step.
#[derive(Debug, Clone)]
pub struct Step {
    /// `m_{t+1}`.
    pub mean: Vec<f64>,
    /// `S_{t+1}`, symmetric.
    pub cov: Mat<f64>,
    /// One-step Jacobians, if requested.
    pub jacobians: Option<StepJacobians>,
}

/// The next state with its tangent (see [`Propagator::step_tangent`]).
#[derive(Debug, Clone)]
pub struct TangentStep {
    /// `m_{t+1}`.
    pub mean: Vec<f64>,
    /// `S_{t+1}`.
    pub cov: Mat<f64>,
    /// Derivatives of `(m_{t+1}, S_{t+1})` with respect to the seed parameters.
    pub tangent: StateTangent,
}

/// Which states of `x_0 .. x_H` are costed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum CostedStates {
    /// `t = 1..=H`: the state after each propagation, `x_0` not costed
    /// (PILCO MATLAB `value.m`).
    Propagated,
    /// `t = 0..H`: each state before it is propagated, `x_H` not costed
    /// (nrontsis/PILCO).
    BeforePropagation,
    /// `t = 0..=H`: all `H + 1` states (DESIGN.md).
    All,
}

impl CostedStates {
    /// Whether `x_t` is costed for a horizon of `h` steps.
    pub fn includes(self, t: usize, h: usize) -> bool {
        match self {
            CostedStates::Propagated => t >= 1 && t <= h,
            CostedStates::BeforePropagation => t < h,
            CostedStates::All => t <= h,
        }
    }
}

/// Horizon and costing convention of the objective
/// `J = Σ_t γ^t E[c(x_t)]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Horizon {
    /// Number of propagation steps `H`.
    pub steps: usize,
    /// Which states are costed.
    pub costed: CostedStates,
    /// Discount `γ` in `(0, 1]` (PILCO's `cost.gamma`); state `x_t` is weighted `γ^t`.
    pub discount: f64,
}

impl Horizon {
    /// `H` steps, every state `x_0 .. x_H` costed, no discount.
    pub fn new(steps: usize) -> Self {
        Self {
            steps,
            costed: CostedStates::All,
            discount: 1.0,
        }
    }

    /// Check the discount.
    pub fn validate(&self) -> Result<(), PropagateError> {
        if !(self.discount > 0.0 && self.discount <= 1.0) {
            return Err(PropagateError::InvalidOptions(format!(
                "discount must be in (0, 1], got {}",
                self.discount
            )));
        }
        Ok(())
    }
}

/// The predicted trajectory and the objective.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// `J = Σ_t γ^t E[c(x_t)]`.
    pub value: f64,
    /// `dJ/dθ`, if requested (length `P`).
    pub gradient: Option<Vec<f64>>,
    /// `m_0 .. m_H`.
    pub means: Vec<Vec<f64>>,
    /// `S_0 .. S_H`.
    pub covs: Vec<Mat<f64>>,
    /// Undiscounted `E[c(x_t)]` for `t = 0..=H`; `None` where not costed.
    pub expected_costs: Vec<Option<f64>>,
}

/// Propagates state distributions through a controller and a dynamics
/// model wired by a [`PlantStructure`]; sizes are checked once, at
/// construction.
pub struct Propagator<'a, Dy: ?Sized, Ct: ?Sized> {
    structure: &'a PlantStructure,
    dynamics: &'a Dy,
    controller: &'a Ct,
    action_dim: usize,
    num_params: usize,
    threads: usize,
}

impl<Dy: ?Sized, Ct: ?Sized> std::fmt::Debug for Propagator<'_, Dy, Ct> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Propagator")
            .field("structure", self.structure)
            .field("action_dim", &self.action_dim)
            .field("num_params", &self.num_params)
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

impl<'a, Dy, Ct> Propagator<'a, Dy, Ct>
where
    Dy: Dynamics + ?Sized,
    Ct: Controller + ?Sized,
{
    /// Wire `controller` and `dynamics` by `structure`: the controller must
    /// take `poli.len()` inputs, the model `dyni.len() + F` inputs and
    /// predict `D` outputs.
    pub fn new(
        structure: &'a PlantStructure,
        dynamics: &'a Dy,
        controller: &'a Ct,
    ) -> Result<Self, PropagateError> {
        let d = structure.state_dim;
        if controller.state_dim() != structure.policy_inputs.len() {
            return Err(PropagateError::Dimension(format!(
                "the controller takes {} inputs, the plant gives it {}",
                controller.state_dim(),
                structure.policy_inputs.len()
            )));
        }
        let f = controller.action_dim();
        if f == 0 {
            return Err(PropagateError::Dimension(
                "the controller has no outputs".into(),
            ));
        }
        let din = structure.dynamics_inputs.len() + f;
        if dynamics.input_dim() != din {
            return Err(PropagateError::Dimension(format!(
                "the dynamics model takes {} inputs, the plant gives it {} ({} state entries + {f} actions)",
                dynamics.input_dim(),
                din,
                structure.dynamics_inputs.len()
            )));
        }
        if dynamics.output_dim() != d {
            return Err(PropagateError::Dimension(format!(
                "the dynamics model predicts {} outputs for a state of dimension {d}",
                dynamics.output_dim()
            )));
        }
        Ok(Self {
            structure,
            dynamics,
            controller,
            action_dim: f,
            num_params: controller.num_params(),
            threads: 1,
        })
    }

    /// Let the reverse sweep ([`Propagator::value_adjoint`]) spread each
    /// dynamics-model call over up to `threads` threads
    /// ([`Dynamics::moments_with_cache_threads`]; 0 and 1 mean none, the
    /// default). The result does not depend on the thread count. Forward
    /// mode ignores it.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The thread count of [`Self::with_threads`].
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The plant structure.
    pub fn structure(&self) -> &PlantStructure {
        self.structure
    }

    /// Number of controller parameters `P`.
    pub fn num_params(&self) -> usize {
        self.num_params
    }

    /// The dynamics model.
    pub(crate) fn dynamics(&self) -> &'a Dy {
        self.dynamics
    }

    /// The controller.
    pub(crate) fn controller(&self) -> &'a Ct {
        self.controller
    }

    /// Action dimension `F`.
    pub(crate) fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// One step from `N(m, s)`, with PILCO's one-step Jacobians if `jacobians`.
    pub fn step(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        jacobians: bool,
    ) -> Result<Step, PropagateError> {
        let d = self.structure.state_dim;
        if !jacobians {
            let (mean, cov, _) = self.propagate(m, s, None)?;
            return Ok(Step {
                mean,
                cov,
                jacobians: None,
            });
        }
        let p = self.num_params;
        let (sm, ss) = local_seed(d, p);
        let (mean, cov, tan) =
            self.propagate(m, s, Some((sm.as_ref(), ss.as_ref(), Some(d + d * d))))?;
        let tan = tan.ok_or_else(|| PropagateError::Dimension("no tangent returned".into()))?;
        let cols = |x: &Mat<f64>, from: usize, n: usize| x.as_ref().subcols(from, n).to_owned();
        let jac = StepJacobians {
            dm_dm: cols(&tan.dm, 0, d),
            dm_ds: cols(&tan.dm, d, d * d),
            ds_dm: cols(&tan.ds, 0, d),
            ds_ds: cols(&tan.ds, d, d * d),
            dm_dp: cols(&tan.dm, d + d * d, p),
            ds_dp: cols(&tan.ds, d + d * d, p),
        };
        Ok(Step {
            mean,
            cov,
            jacobians: Some(jac),
        })
    }

    /// One step from `N(m, s)` whose derivatives with respect to `K`
    /// parameters are `tangent`; the controller's direct parameter
    /// derivatives are added into tangent columns
    /// `param_offset..param_offset + P` when `param_offset` is given.
    pub fn step_tangent(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        tangent: &StateTangent,
        param_offset: Option<usize>,
    ) -> Result<TangentStep, PropagateError> {
        let d = self.structure.state_dim;
        let k = tangent.dm.ncols();
        if tangent.dm.nrows() != d || tangent.ds.nrows() != d * d || tangent.ds.ncols() != k {
            return Err(PropagateError::Dimension(format!(
                "tangent of sizes {}x{} and {}x{} for D = {d}",
                tangent.dm.nrows(),
                tangent.dm.ncols(),
                tangent.ds.nrows(),
                tangent.ds.ncols()
            )));
        }
        let (mean, cov, tan) = self.propagate(
            m,
            s,
            Some((tangent.dm.as_ref(), tangent.ds.as_ref(), param_offset)),
        )?;
        let tangent = tan.ok_or_else(|| PropagateError::Dimension("no tangent returned".into()))?;
        Ok(TangentStep { mean, cov, tangent })
    }

    /// The core of one step; `seed = (dm, ds, param_offset)`.
    #[allow(clippy::type_complexity)]
    fn propagate(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        seed: Option<(MatRef<'_, f64>, MatRef<'_, f64>, Option<usize>)>,
    ) -> Result<(Vec<f64>, Mat<f64>, Option<StateTangent>), PropagateError> {
        let st = self.structure;
        let d0 = st.state_dim;
        check_state(d0, m, s)?;
        let d1 = st.augmented_dim();
        let d2 = d1 + self.action_dim;
        let cap = d2 + d0;
        let derivs = seed.is_some();
        let param_offset = seed.and_then(|(_, _, p)| p);
        let mut joint = Joint::new(cap, m, s, seed.map(|(dm, ds, _)| (dm, ds)));

        // 1. Angles -> [sin, cos] (gTrig).
        if let Some(trig) = &st.trig {
            let sm = trig.moments(ColRef::from_slice(m), s)?;
            let inputs: Vec<usize> = (0..d0).collect();
            joint.append(
                &inputs,
                &Block::from_squash("angle augmentation", &sm, derivs),
            )?;
        }

        // 2. The controller at the policy inputs.
        let (pm, ps) = joint.gather(&st.policy_inputs);
        let cm = self.controller.moments(&pm, ps.as_ref(), derivs)?;
        let block = Block {
            what: "controller",
            mean: cm.mean.clone(),
            cov: cm.cov.as_ref(),
            c: cm.c.as_ref(),
            jac: cm.derivs.as_ref().map(|dv| BlockJac {
                dm_dm: dv.dm_dm.as_ref(),
                dm_ds: dv.dm_ds.as_ref(),
                ds_dm: dv.ds_dm.as_ref(),
                ds_ds: dv.ds_ds.as_ref(),
                dc_dm: dv.dc_dm.as_ref(),
                dc_ds: dv.dc_ds.as_ref(),
                params: param_offset.map(|offset| ParamJac {
                    offset,
                    dm: dv.dm_dp.as_ref(),
                    ds: dv.ds_dp.as_ref(),
                    dc: dv.dc_dp.as_ref(),
                }),
            }),
        };
        joint.append(&st.policy_inputs, &block)?;

        // 3. The dynamics model at [z[dyni], u].
        let gin: Vec<usize> = st.dynamics_inputs.iter().copied().chain(d1..d2).collect();
        let (gm, gs) = joint.gather(&gin);
        let mo = self.dynamics.moments(&gm, gs.as_ref(), derivs)?;
        let block = Block {
            what: "dynamics model",
            mean: mo.mean.clone(),
            cov: mo.cov.as_ref(),
            c: mo.v.as_ref(),
            jac: mo.derivs.as_ref().map(|dv| BlockJac {
                dm_dm: dv.dm_dmu.as_ref(),
                dm_ds: dv.dm_dsigma.as_ref(),
                ds_dm: dv.ds_dmu.as_ref(),
                ds_ds: dv.ds_dsigma.as_ref(),
                dc_dm: dv.dv_dmu.as_ref(),
                dc_ds: dv.dv_dsigma.as_ref(),
                params: None,
            }),
        };
        joint.append(&gin, &block)?;

        // 4. x_{t+1} = P z: f, plus x_t on difference coordinates.
        let src = |e: usize| st.next_state_sources(e, d2);
        let mut cov = Mat::<f64>::zeros(d0, d0);
        let mean = next_state(st, d2, &joint.mean, &joint.cov, &mut cov);
        let tangent = joint.tan.as_ref().map(|t| {
            let k = t.k;
            let mut dm = Mat::<f64>::zeros(d0, k);
            let mut ds = Mat::<f64>::zeros(d0 * d0, k);
            for q in 0..k {
                for a in 0..d0 {
                    let (ia, na) = src(a);
                    dm[(a, q)] = ia[..na].iter().map(|&i| t.dmean[(i, q)]).sum();
                    for b in 0..=a {
                        let (ib, nb) = src(b);
                        let mut v = 0.0;
                        for &i in &ia[..na] {
                            for &j in &ib[..nb] {
                                v += 0.5
                                    * (t.dcov[(vec_index(i, j, cap), q)]
                                        + t.dcov[(vec_index(j, i, cap), q)]);
                            }
                        }
                        ds[(vec_index(a, b, d0), q)] = v;
                        ds[(vec_index(b, a, d0), q)] = v;
                    }
                }
            }
            StateTangent { dm, ds }
        });
        Ok((mean, cov, tangent))
    }

    /// Predict `x_0 .. x_H` from `initial` and evaluate
    /// `J = Σ_t γ^t E[c(x_t)]`, with `dJ/dθ` if `gradient`.
    pub fn value<C: Cost + ?Sized>(
        &self,
        initial: &GaussianInput,
        horizon: &Horizon,
        cost: &C,
        gradient: bool,
    ) -> Result<Prediction, PropagateError> {
        let d = self.structure.state_dim;
        check_objective(horizon, cost.dim(), d, initial)?;
        let h = horizon.steps;
        let p = self.num_params;
        let mut m = initial.mean.clone();
        let mut s = initial.cov.clone();
        let mut tan = gradient.then(|| StateTangent::zeros(d, p));
        let mut value = 0.0;
        let mut grad = vec![0.0; p];
        let mut means = Vec::with_capacity(h + 1);
        let mut covs = Vec::with_capacity(h + 1);
        let mut expected_costs = Vec::with_capacity(h + 1);
        let mut weight = 1.0;
        for t in 0..=h {
            if horizon.costed.includes(t, h) {
                let cm = expected_cost(cost, t, &m, s.as_ref())?;
                value += weight * cm.mean;
                if let Some(tn) = &tan {
                    accumulate_cost_gradient(&cm, tn, weight, &mut grad);
                }
                expected_costs.push(Some(cm.mean));
            } else {
                expected_costs.push(None);
            }
            if t == h {
                means.push(m);
                covs.push(s);
                break;
            }
            let seed = tan
                .as_ref()
                .map(|tn| (tn.dm.as_ref(), tn.ds.as_ref(), Some(0)));
            let (m_next, s_next, tan_next) = self
                .propagate(&m, s.as_ref(), seed)
                .map_err(|e| PropagateError::at(t, e))?;
            means.push(std::mem::replace(&mut m, m_next));
            covs.push(std::mem::replace(&mut s, s_next));
            if gradient {
                tan = tan_next;
            }
            weight *= horizon.discount;
        }
        check_gradient(&grad)?;
        Ok(Prediction {
            value,
            gradient: gradient.then_some(grad),
            means,
            covs,
            expected_costs,
        })
    }
}

/// `grad += w (∂E[c]/∂m · dm + ⟨∂E[c]/∂S, dS⟩)`.
fn accumulate_cost_gradient(cm: &CostMoments, tn: &StateTangent, w: f64, grad: &mut [f64]) {
    let d = tn.dm.nrows();
    for (q, g) in grad.iter_mut().enumerate() {
        let mut v = 0.0;
        for a in 0..d {
            v += cm.dmean_dm[a] * tn.dm[(a, q)];
        }
        for b in 0..d {
            for a in 0..d {
                v += cm.dmean_ds[(a, b)] * tn.ds[(vec_index(a, b, d), q)];
            }
        }
        *g += w * v;
    }
}
