//! The optimal-control problem: [`OcpBuilder`] collects and validates the pieces, [`Ocp`] is the
//! validated problem with its discrete dynamics, costs, bounds and stage constraints (CBFs
//! already written through the dynamics, soft constraints with their slacks).

use std::rc::Rc;

use crate::error::OcpError;
use crate::expr::{Expr, SharedGraph};
use crate::graph::{ExprGraph, SymbolKind};
use crate::integrator::{Integrator, discretize};
use crate::kernels::Kernel;
use crate::node::{Id, SymbolId};

/// Lower and upper bound of a variable or constraint (`+-inf` where absent).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    /// Lower bound.
    pub lb: f64,
    /// Upper bound.
    pub ub: f64,
}

impl Bounds {
    /// No bound on either side.
    pub const FREE: Bounds = Bounds {
        lb: f64::NEG_INFINITY,
        ub: f64::INFINITY,
    };
}

/// Whether a CBF constraint must hold or may be relaxed by a penalised slack.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Softness {
    /// The constraint must hold.
    Hard,
    /// The constraint becomes `... >= delta_k` with a free slack `delta_k` per stage and the
    /// stage cost `weight * delta_k^2`.
    Soft {
        /// Penalty weight of the slack (`> 0`).
        weight: f64,
    },
}

/// A named constraint `lb <= expr <= ub`.
#[derive(Clone, Debug, PartialEq)]
pub struct Constraint {
    /// Name (unique in the problem).
    pub name: String,
    /// The constrained expression.
    pub expr: Id,
    /// Its bounds.
    pub bounds: Bounds,
}

enum Dynamics {
    Continuous {
        rhs: Vec<Id>,
        integrator: Integrator,
    },
    Discrete(Vec<Id>),
}

struct CbfSpec {
    name: String,
    barrier: Id,
    rate: f64,
    softness: Softness,
}

/// Collects the pieces of a problem, checking each as it comes; [`OcpBuilder::build`] checks the
/// whole and writes the CBFs through the dynamics.
pub struct OcpBuilder {
    graph: SharedGraph,
    states: Vec<SymbolId>,
    controls: Vec<SymbolId>,
    parameters: Vec<SymbolId>,
    /// Parameters referenced by name before (or without) being declared.
    parameter_refs: Vec<SymbolId>,
    horizon: Option<usize>,
    dt: Option<f64>,
    dynamics: Option<Dynamics>,
    stage_cost: Vec<Id>,
    terminal_cost: Vec<Id>,
    bounds: Vec<(SymbolId, Bounds)>,
    constraints: Vec<Constraint>,
    terminal_constraints: Vec<Constraint>,
    cbfs: Vec<CbfSpec>,
}

/// Which symbols a piece of the problem may depend on.
#[derive(Clone, Copy)]
enum Scope {
    /// `x`, `u`, `p`.
    Stage,
    /// `x`, `p`.
    StateOnly,
}

fn check_bounds(name: &str, lb: f64, ub: f64) -> Result<Bounds, OcpError> {
    if lb.is_nan() || ub.is_nan() {
        return Err(OcpError::NanBound {
            name: name.to_owned(),
        });
    }
    if lb > ub {
        return Err(OcpError::InvertedBounds {
            name: name.to_owned(),
            lb,
            ub,
        });
    }
    Ok(Bounds { lb, ub })
}

fn check_identifier(name: &str) -> Result<(), OcpError> {
    let mut chars = name.chars();
    let ok = chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_');
    if ok {
        Ok(())
    } else {
        Err(OcpError::InvalidName {
            name: name.to_owned(),
            reason: "names must be identifiers: a letter or `_`, then letters, digits or `_`"
                .to_owned(),
        })
    }
}

impl OcpBuilder {
    /// A new, empty problem called `name`.
    pub fn new(name: &str) -> Self {
        OcpBuilder {
            graph: Expr::new_graph(name),
            states: Vec::new(),
            controls: Vec::new(),
            parameters: Vec::new(),
            parameter_refs: Vec::new(),
            horizon: None,
            dt: None,
            dynamics: None,
            stage_cost: Vec::new(),
            terminal_cost: Vec::new(),
            bounds: Vec::new(),
            constraints: Vec::new(),
            terminal_constraints: Vec::new(),
            cbfs: Vec::new(),
        }
    }

    fn name(&self) -> String {
        self.graph.borrow().name().to_owned()
    }

    fn declare(&mut self, name: &str, kind: SymbolKind) -> Result<SymbolId, OcpError> {
        check_identifier(name)?;
        self.check_unique(name)?;
        self.graph.borrow_mut().add_symbol(name, kind)
    }

    fn check_unique(&self, name: &str) -> Result<(), OcpError> {
        let is_constraint = self
            .constraints
            .iter()
            .chain(&self.terminal_constraints)
            .any(|c| c.name == name)
            || self.cbfs.iter().any(|c| c.name == name);
        if is_constraint {
            return Err(OcpError::DuplicateName {
                name: name.to_owned(),
                problem: self.name(),
                existing: "constraint".to_owned(),
            });
        }
        Ok(())
    }

    fn check_constraint_name(&self, name: &str) -> Result<(), OcpError> {
        check_identifier(name)?;
        self.check_unique(name)?;
        if let Some(s) = self.graph.borrow().find_symbol(name) {
            return Err(OcpError::DuplicateName {
                name: name.to_owned(),
                problem: self.name(),
                existing: self.graph.borrow().symbol(s).kind.describe().to_owned(),
            });
        }
        Ok(())
    }

    /// Declares the states, in order, and returns them.
    pub fn states<const K: usize>(&mut self, names: [&str; K]) -> Result<[Expr; K], OcpError> {
        self.declare_all(names, SymbolKind::State)
    }

    /// Declares the controls, in order, and returns them.
    pub fn controls<const K: usize>(&mut self, names: [&str; K]) -> Result<[Expr; K], OcpError> {
        self.declare_all(names, SymbolKind::Control)
    }

    /// Declares parameters, in order (appended to those declared before), and returns them.
    pub fn parameters<const K: usize>(&mut self, names: [&str; K]) -> Result<[Expr; K], OcpError> {
        self.declare_all(names, SymbolKind::Parameter)
    }

    fn declare_all<const K: usize>(
        &mut self,
        names: [&str; K],
        kind: SymbolKind,
    ) -> Result<[Expr; K], OcpError> {
        let mut ids = [SymbolId(0); K];
        for (slot, name) in ids.iter_mut().zip(names) {
            *slot = self.declare_one(name, kind)?;
        }
        Ok(ids.map(|s| Expr::of_symbol(&self.graph, s)))
    }

    fn declare_one(&mut self, name: &str, kind: SymbolKind) -> Result<SymbolId, OcpError> {
        if kind == SymbolKind::Parameter
            && let Some(pos) = self
                .parameter_refs
                .iter()
                .position(|&s| self.graph.borrow().symbol(s).name == name)
        {
            let s = self.parameter_refs.remove(pos);
            self.parameters.push(s);
            return Ok(s);
        }
        let s = self.declare(name, kind)?;
        match kind {
            SymbolKind::State => self.states.push(s),
            SymbolKind::Control => self.controls.push(s),
            _ => self.parameters.push(s),
        }
        Ok(s)
    }

    /// Declares one state.
    pub fn state(&mut self, name: &str) -> Result<Expr, OcpError> {
        let [x] = self.states([name])?;
        Ok(x)
    }

    /// Declares one control.
    pub fn control(&mut self, name: &str) -> Result<Expr, OcpError> {
        let [u] = self.controls([name])?;
        Ok(u)
    }

    /// Declares one parameter.
    pub fn parameter(&mut self, name: &str) -> Result<Expr, OcpError> {
        let [p] = self.parameters([name])?;
        Ok(p)
    }

    /// A parameter by name, declared already or to be declared later with
    /// [`OcpBuilder::parameter`]; [`OcpBuilder::build`] fails if it is used but never declared.
    /// This lets helpers build expressions over parameters the caller declares.
    pub fn parameter_ref(&mut self, name: &str) -> Result<Expr, OcpError> {
        let existing = self.graph.borrow().find_symbol(name);
        if let Some(s) = existing {
            let kind = self.graph.borrow().symbol(s).kind;
            if kind != SymbolKind::Parameter {
                return Err(OcpError::DuplicateName {
                    name: name.to_owned(),
                    problem: self.name(),
                    existing: kind.describe().to_owned(),
                });
            }
            return Ok(Expr::of_symbol(&self.graph, s));
        }
        let s = self.declare(name, SymbolKind::Parameter)?;
        self.parameter_refs.push(s);
        Ok(Expr::of_symbol(&self.graph, s))
    }

    /// A declared symbol (state, control or parameter) by name.
    pub fn symbol(&self, name: &str) -> Result<Expr, OcpError> {
        let s = self.declared_symbol(name)?;
        Ok(Expr::of_symbol(&self.graph, s))
    }

    fn declared_symbol(&self, name: &str) -> Result<SymbolId, OcpError> {
        let found = self.graph.borrow().find_symbol(name);
        match found {
            Some(s) if !self.parameter_refs.contains(&s) => Ok(s),
            _ => Err(OcpError::UnknownSymbol {
                name: name.to_owned(),
                problem: self.name(),
            }),
        }
    }

    /// A constant in this problem's graph.
    pub fn constant(&self, value: f64) -> Expr {
        Expr::constant(&self.graph, value)
    }

    /// The number of stages `N` (at least 1).
    pub fn horizon(&mut self, n: usize) -> Result<&mut Self, OcpError> {
        if n == 0 {
            return Err(OcpError::ZeroHorizon {
                problem: self.name(),
            });
        }
        self.horizon = Some(n);
        Ok(self)
    }

    /// The sampling time of one stage in seconds (finite, `> 0`).
    pub fn dt(&mut self, dt: f64) -> Result<&mut Self, OcpError> {
        if !dt.is_finite() {
            return Err(OcpError::NonFiniteValue {
                what: format!("dt of problem \"{}\"", self.name()),
                value: dt,
            });
        }
        if dt <= 0.0 {
            return Err(OcpError::NonPositiveDt {
                problem: self.name(),
                dt,
            });
        }
        self.dt = Some(dt);
        Ok(self)
    }

    /// Checks that `e` belongs to this problem, is valid, and uses only symbols allowed in `scope`.
    fn check_expr(&self, e: &Expr, context: &str, scope: Scope) -> Result<Id, OcpError> {
        if !Rc::ptr_eq(e.graph(), &self.graph) {
            let foreign = e.graph().borrow();
            let symbol = foreign.symbols_used(&[e.id()]).first().map_or_else(
                || "<constant>".to_owned(),
                |&s| foreign.symbol(s).name.clone(),
            );
            return Err(OcpError::ForeignExpression {
                expected: self.name(),
                found: foreign.name().to_owned(),
                symbol,
            });
        }
        let g = self.graph.borrow();
        if let Some(err) = g.error(e.id()) {
            return Err(err.clone());
        }
        for s in g.symbols_used(&[e.id()]) {
            let sym = g.symbol(s);
            let allowed = match sym.kind {
                SymbolKind::State | SymbolKind::Parameter => true,
                SymbolKind::Control => matches!(scope, Scope::Stage),
                SymbolKind::Slack | SymbolKind::Multiplier | SymbolKind::Free => false,
            };
            if !allowed {
                return Err(OcpError::SymbolNotAllowed {
                    context: context.to_owned(),
                    kind: sym.kind.describe().to_owned(),
                    symbol: sym.name.clone(),
                });
            }
        }
        Ok(e.id())
    }

    fn check_exprs(&self, es: &[Expr], context: &str, scope: Scope) -> Result<Vec<Id>, OcpError> {
        es.iter()
            .map(|e| self.check_expr(e, context, scope))
            .collect()
    }

    fn set_dynamics(&mut self, dynamics: Dynamics) -> Result<&mut Self, OcpError> {
        if self.dynamics.is_some() {
            return Err(OcpError::GivenTwice {
                problem: self.name(),
                what: "dynamics".to_owned(),
            });
        }
        self.dynamics = Some(dynamics);
        Ok(self)
    }

    fn check_dynamics_len(&self, got: usize) -> Result<(), OcpError> {
        if got != self.states.len() {
            return Err(OcpError::DimensionMismatch {
                what: format!(
                    "dynamics of problem \"{}\" (one entry per state)",
                    self.name()
                ),
                expected: self.states.len(),
                got,
            });
        }
        Ok(())
    }

    /// Continuous dynamics `dx/dt = rhs(x, u, p)`, discretised with `integrator` over `dt`.
    pub fn continuous_dynamics(
        &mut self,
        rhs: &[Expr],
        integrator: Integrator,
    ) -> Result<&mut Self, OcpError> {
        self.check_dynamics_len(rhs.len())?;
        if integrator.substeps() == 0 {
            return Err(OcpError::ZeroSubsteps {
                problem: self.name(),
            });
        }
        let rhs = self.check_exprs(rhs, "dynamics", Scope::Stage)?;
        self.set_dynamics(Dynamics::Continuous { rhs, integrator })
    }

    /// Discrete dynamics `x_{k+1} = next(x_k, u_k, p)`.
    pub fn discrete_dynamics(&mut self, next: &[Expr]) -> Result<&mut Self, OcpError> {
        self.check_dynamics_len(next.len())?;
        let next = self.check_exprs(next, "dynamics", Scope::Stage)?;
        self.set_dynamics(Dynamics::Discrete(next))
    }

    /// Adds a term `l(x_k, u_k, p)` to the cost of every stage `k < N`.
    pub fn stage_cost(&mut self, l: &Expr) -> Result<&mut Self, OcpError> {
        let id = self.check_expr(l, "stage cost", Scope::Stage)?;
        self.stage_cost.push(id);
        Ok(self)
    }

    /// Adds a term `l_N(x_N, p)` to the terminal cost.
    pub fn terminal_cost(&mut self, l: &Expr) -> Result<&mut Self, OcpError> {
        let id = self.check_expr(l, "terminal cost", Scope::StateOnly)?;
        self.terminal_cost.push(id);
        Ok(self)
    }

    /// Bounds `lb <= v <= ub` on the state or control named `name` (`+-inf` for none).
    /// State bounds apply at stages `1..=N` (`x_0` is given), control bounds at `0..N`.
    pub fn bounds(&mut self, name: &str, lb: f64, ub: f64) -> Result<&mut Self, OcpError> {
        let sid = self.declared_symbol(name)?;
        let kind = self.graph.borrow().symbol(sid).kind;
        if !matches!(kind, SymbolKind::State | SymbolKind::Control) {
            return Err(OcpError::SymbolNotAllowed {
                context: "bounds".to_owned(),
                kind: kind.describe().to_owned(),
                symbol: name.to_owned(),
            });
        }
        let b = check_bounds(name, lb, ub)?;
        self.bounds.retain(|(other, _)| *other != sid);
        self.bounds.push((sid, b));
        Ok(self)
    }

    /// A path constraint `lb <= g(x_k, u_k, p) <= ub` at every stage `k < N`.
    pub fn constraint(
        &mut self,
        name: &str,
        g: &Expr,
        lb: f64,
        ub: f64,
    ) -> Result<&mut Self, OcpError> {
        let c = self.checked_constraint(name, g, lb, ub, Scope::Stage)?;
        self.constraints.push(c);
        Ok(self)
    }

    /// A terminal constraint `lb <= g_N(x_N, p) <= ub`.
    pub fn terminal_constraint(
        &mut self,
        name: &str,
        g: &Expr,
        lb: f64,
        ub: f64,
    ) -> Result<&mut Self, OcpError> {
        let c = self.checked_constraint(name, g, lb, ub, Scope::StateOnly)?;
        self.terminal_constraints.push(c);
        Ok(self)
    }

    fn checked_constraint(
        &self,
        name: &str,
        g: &Expr,
        lb: f64,
        ub: f64,
        scope: Scope,
    ) -> Result<Constraint, OcpError> {
        self.check_constraint_name(name)?;
        let context = match scope {
            Scope::Stage => format!("constraint `{name}`"),
            Scope::StateOnly => format!("terminal constraint `{name}`"),
        };
        let expr = self.check_expr(g, &context, scope)?;
        let bounds = check_bounds(name, lb, ub)?;
        Ok(Constraint {
            name: name.to_owned(),
            expr,
            bounds,
        })
    }

    /// The discrete-time control-barrier-function constraint
    /// `h(x_{k+1}) - h(x_k) + rate * h(x_k) >= 0` for `k < N`, with `h(x_{k+1})` written through
    /// the dynamics so that it is a stage constraint in `(x_k, u_k)`. `h` may depend on states and
    /// parameters; `rate` lies in `(0, 1]`. A soft constraint gets a free slack `delta_k`
    /// (`... >= delta_k`) named `<name>_slack` and the stage cost `weight * delta_k^2`.
    pub fn cbf(
        &mut self,
        name: &str,
        h: &Expr,
        rate: f64,
        softness: Softness,
    ) -> Result<&mut Self, OcpError> {
        self.check_constraint_name(name)?;
        if !(rate > 0.0 && rate <= 1.0) {
            return Err(OcpError::CbfRateOutOfRange {
                constraint: name.to_owned(),
                rate,
            });
        }
        if let Softness::Soft { weight } = softness {
            if !weight.is_finite() {
                return Err(OcpError::NonFiniteValue {
                    what: format!("slack weight of `{name}`"),
                    value: weight,
                });
            }
            if weight <= 0.0 {
                return Err(OcpError::NonPositiveSlackWeight {
                    constraint: name.to_owned(),
                    weight,
                });
            }
        }
        let barrier = self.check_expr(h, &format!("barrier of CBF `{name}`"), Scope::StateOnly)?;
        self.cbfs.push(CbfSpec {
            name: name.to_owned(),
            barrier,
            rate,
            softness,
        });
        Ok(self)
    }

    /// Checks the whole problem, discretises the dynamics, writes the CBFs through them and
    /// derives every kernel (exact Jacobians and Hessians).
    pub fn build(self) -> Result<Ocp, OcpError> {
        let name = self.name();
        let missing = |what: &str| OcpError::Missing {
            problem: name.clone(),
            what: what.to_owned(),
        };
        if self.states.is_empty() {
            return Err(missing("states"));
        }
        let horizon = self.horizon.ok_or_else(|| missing("horizon"))?;
        let dt = self.dt.ok_or_else(|| missing("dt"))?;
        let dynamics = self.dynamics.as_ref().ok_or_else(|| missing("dynamics"))?;
        self.check_parameter_refs()?;

        let mut g = self.graph.borrow_mut();
        let next = match dynamics {
            Dynamics::Discrete(next) => next.clone(),
            Dynamics::Continuous { rhs, integrator } => {
                discretize(&mut g, rhs, &self.states, dt, *integrator)
            }
        };
        if let Some(err) = g.first_error(&next) {
            return Err(err.clone());
        }

        let mut stage_cost_terms = self.stage_cost.clone();
        let mut constraints = self.constraints.clone();
        let mut slacks = Vec::new();
        for cbf in &self.cbfs {
            let mut expr = cbf_constraint(&mut g, &self.states, &next, cbf.barrier, cbf.rate);
            if let Softness::Soft { weight } = cbf.softness {
                let slack_name = format!("{}_slack", cbf.name);
                if g.find_symbol(&slack_name).is_some() {
                    return Err(OcpError::DuplicateName {
                        name: slack_name,
                        problem: name.clone(),
                        existing: "symbol".to_owned(),
                    });
                }
                let s = g.add_symbol(&slack_name, SymbolKind::Slack)?;
                let delta = g.symbol_node(s);
                expr = g.sub(expr, delta);
                let d2 = g.powi(delta, 2);
                stage_cost_terms.push(g.scale(weight, d2));
                slacks.push(s);
            }
            if let Some(err) = g.error(expr) {
                return Err(err.clone());
            }
            constraints.push(Constraint {
                name: cbf.name.clone(),
                expr,
                bounds: Bounds {
                    lb: 0.0,
                    ub: f64::INFINITY,
                },
            });
        }
        let stage_cost = g.sum(stage_cost_terms);
        let terminal_cost = g.sum(self.terminal_cost.iter().copied());

        let bounds_of = |s: &SymbolId| {
            self.bounds
                .iter()
                .find(|(b, _)| b == s)
                .map_or(Bounds::FREE, |(_, b)| *b)
        };
        let state_bounds = self.states.iter().map(bounds_of).collect();
        let mut inputs = self.controls.clone();
        inputs.extend(&slacks);
        let input_bounds = inputs.iter().map(bounds_of).collect();
        drop(g);

        let mut ocp = Ocp {
            graph: self.graph.clone(),
            name,
            states: self.states.clone(),
            inputs,
            n_controls: self.controls.len(),
            parameters: self.parameters.clone(),
            horizon,
            dt,
            dynamics: next,
            stage_cost,
            terminal_cost,
            state_bounds,
            input_bounds,
            constraints,
            terminal_constraints: self.terminal_constraints.clone(),
            kernels: Vec::new(),
        };
        ocp.kernels = crate::kernels::derive(&ocp);
        Ok(ocp)
    }

    fn check_parameter_refs(&self) -> Result<(), OcpError> {
        if self.parameter_refs.is_empty() {
            return Ok(());
        }
        let mut places: Vec<(String, Vec<Id>)> = Vec::new();
        if let Some(Dynamics::Continuous { rhs: d, .. } | Dynamics::Discrete(d)) = &self.dynamics {
            places.push(("the dynamics".to_owned(), d.clone()));
        }
        places.push(("the stage cost".to_owned(), self.stage_cost.clone()));
        places.push(("the terminal cost".to_owned(), self.terminal_cost.clone()));
        for c in self.constraints.iter().chain(&self.terminal_constraints) {
            places.push((format!("constraint `{}`", c.name), vec![c.expr]));
        }
        for c in &self.cbfs {
            places.push((format!("CBF `{}`", c.name), vec![c.barrier]));
        }
        let g = self.graph.borrow();
        for &r in &self.parameter_refs {
            if let Some((used_in, _)) = places
                .iter()
                .find(|(_, roots)| g.symbols_used(roots).contains(&r))
            {
                return Err(OcpError::UndeclaredParameter {
                    name: g.symbol(r).name.clone(),
                    used_in: used_in.clone(),
                });
            }
        }
        Ok(())
    }
}

/// `h(F(x, u, p)) - h(x) + rate * h(x)`.
fn cbf_constraint(
    g: &mut ExprGraph,
    states: &[SymbolId],
    next: &[Id],
    barrier: Id,
    rate: f64,
) -> Id {
    let mut map = vec![None; g.symbols().len()];
    for (s, &n) in states.iter().zip(next) {
        map[s.index()] = Some(n);
    }
    let h_next = g.substitute(&[barrier], &map)[0];
    let decay = g.scale(1.0 - rate, barrier);
    g.sub(h_next, decay)
}

/// A validated optimal-control problem with `N` stages:
///
/// ```text
/// min  sum_{k<N} l(x_k, u_k, p) + l_N(x_N, p)
/// s.t. x_{k+1} = F(x_k, u_k, p),  bounds on x_k (k >= 1) and u_k,
///      lb <= g(x_k, u_k, p) <= ub (k < N),  lb <= g_N(x_N, p) <= ub.
/// ```
///
/// `u` holds the controls followed by the slacks of soft constraints.
pub struct Ocp {
    graph: SharedGraph,
    name: String,
    states: Vec<SymbolId>,
    inputs: Vec<SymbolId>,
    n_controls: usize,
    parameters: Vec<SymbolId>,
    horizon: usize,
    dt: f64,
    dynamics: Vec<Id>,
    stage_cost: Id,
    terminal_cost: Id,
    state_bounds: Vec<Bounds>,
    input_bounds: Vec<Bounds>,
    constraints: Vec<Constraint>,
    terminal_constraints: Vec<Constraint>,
    kernels: Vec<Kernel>,
}

impl Ocp {
    /// Starts a problem called `name`.
    pub fn builder(name: &str) -> OcpBuilder {
        OcpBuilder::new(name)
    }

    /// The problem's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The graph holding every expression of the problem (and of its derivatives).
    pub fn graph(&self) -> std::cell::Ref<'_, ExprGraph> {
        self.graph.borrow()
    }

    /// The states, in order.
    pub fn states(&self) -> &[SymbolId] {
        &self.states
    }

    /// The stage inputs: controls, then slacks.
    pub fn inputs(&self) -> &[SymbolId] {
        &self.inputs
    }

    /// Number of controls (the first entries of [`Ocp::inputs`]).
    pub fn n_controls(&self) -> usize {
        self.n_controls
    }

    /// Number of slacks (the last entries of [`Ocp::inputs`]).
    pub fn n_slacks(&self) -> usize {
        self.inputs.len() - self.n_controls
    }

    /// The parameters, in order.
    pub fn parameters(&self) -> &[SymbolId] {
        &self.parameters
    }

    /// Number of stages `N`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Sampling time in seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The discrete dynamics `F`, one expression per state.
    pub fn dynamics(&self) -> &[Id] {
        &self.dynamics
    }

    /// The stage cost `l` (slack penalties included).
    pub fn stage_cost(&self) -> Id {
        self.stage_cost
    }

    /// The terminal cost `l_N`.
    pub fn terminal_cost(&self) -> Id {
        self.terminal_cost
    }

    /// Bounds of each state.
    pub fn state_bounds(&self) -> &[Bounds] {
        &self.state_bounds
    }

    /// Bounds of each stage input (slacks are free).
    pub fn input_bounds(&self) -> &[Bounds] {
        &self.input_bounds
    }

    /// Stage constraints: path constraints, then CBF constraints, in the order given.
    pub fn constraints(&self) -> &[Constraint] {
        &self.constraints
    }

    /// Terminal constraints.
    pub fn terminal_constraints(&self) -> &[Constraint] {
        &self.terminal_constraints
    }

    /// The kernels (functions with their exact derivatives) that code generation emits.
    pub fn kernels(&self) -> &[Kernel] {
        &self.kernels
    }

    /// The kernel called `name`.
    pub fn kernel(&self, name: &str) -> Option<&Kernel> {
        self.kernels.iter().find(|k| k.name == name)
    }

    pub(crate) fn shared_graph(&self) -> &SharedGraph {
        &self.graph
    }
}

impl std::fmt::Debug for OcpBuilder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OcpBuilder")
            .field("name", &self.name())
            .field("states", &self.states.len())
            .field("controls", &self.controls.len())
            .field("parameters", &self.parameters.len())
            .field("horizon", &self.horizon)
            .field("dt", &self.dt)
            .finish_non_exhaustive()
    }
}

impl std::fmt::Debug for Ocp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ocp")
            .field("name", &self.name)
            .field("nx", &self.states.len())
            .field("nu", &self.inputs.len())
            .field("np", &self.parameters.len())
            .field("n", &self.horizon)
            .field("ng", &self.constraints.len())
            .finish_non_exhaustive()
    }
}
