//! Emission: sizes, names, bounds and sparsity tables as consts, each kernel as a function of
//! fixed-size arrays with straight-line SSA code, and the `runtime::OcpProblem` impl.

use ocp_dsl::{BinaryOp, Kernel, KernelOutput, Ocp, UnaryOp};
use proc_macro2::{Ident, Literal, Span, TokenStream};
use quote::{format_ident, quote};

use crate::lower::{LoweredKernel, Op, Operand, lower};
use crate::{CodegenError, Config};

fn ident(name: &str) -> Ident {
    Ident::new(name, Span::call_site())
}

/// A path like `runtime::math` as tokens.
fn path(p: &str) -> TokenStream {
    let segments = p.split("::").map(ident);
    quote!(#(#segments)::*)
}

/// A finite or infinite `f64` as an expression.
fn float(v: f64) -> TokenStream {
    if v == f64::INFINITY {
        quote!(f64::INFINITY)
    } else if v == f64::NEG_INFINITY {
        quote!(f64::NEG_INFINITY)
    } else if v < 0.0 {
        let lit = Literal::f64_unsuffixed(-v);
        quote!(-#lit)
    } else {
        let lit = Literal::f64_unsuffixed(v);
        quote!(#lit)
    }
}

fn floats(values: impl IntoIterator<Item = f64>) -> TokenStream {
    let items = values.into_iter().map(float);
    quote!([#(#items),*])
}

fn indices(values: impl IntoIterator<Item = usize>) -> Result<TokenStream, CodegenError> {
    let items = values
        .into_iter()
        .map(|v| {
            u16::try_from(v).map(Literal::u16_unsuffixed).map_err(|_| {
                CodegenError::TooLarge(format!("index {v} does not fit a u16 sparsity table"))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(quote!([#(#items),*]))
}

fn strings(values: impl IntoIterator<Item = String>) -> TokenStream {
    let items = values.into_iter().map(|s| Literal::string(&s));
    quote!([#(#items),*])
}

/// The size constant of argument `arg` of kernel `kernel` (`x` is `NX`, ...).
fn arg_size(kernel: &str, arg: &str) -> Ident {
    let terminal = kernel.starts_with("terminal");
    ident(match arg {
        "x" | "lam_dynamics" => "NX",
        "u" => "NU",
        "p" => "NP",
        "lam_constraints" if terminal => "NG_TERMINAL",
        _ => "NG",
    })
}

/// The size constant of the output of `kernel`.
fn output_size(kernel: &Kernel) -> Ident {
    match (&kernel.output, kernel.pattern_name) {
        (KernelOutput::Sparse(_), Some(pattern)) => format_ident!("NNZ_{}", pattern),
        _ if kernel.name == "dynamics" => ident("NX"),
        _ if kernel.name == "stage_linearization" => ident("STAGE_LINEARIZATION_LEN"),
        _ if kernel.name == "stage_values" => ident("STAGE_VALUES_LEN"),
        _ if kernel.name.starts_with("terminal") => ident("NG_TERMINAL"),
        _ => ident("NG"),
    }
}

struct Emitter<'a> {
    kernel: &'a Kernel,
    math: TokenStream,
}

impl Emitter<'_> {
    fn operand(&self, o: Operand) -> TokenStream {
        match o {
            Operand::Temp(n) => {
                let t = format_ident!("t{}", n);
                quote!(#t)
            }
            Operand::Input { arg, index } => {
                let a = ident(self.kernel.args[arg].name);
                let i = Literal::usize_unsuffixed(index);
                quote!(#a[#i])
            }
            Operand::Scalar(n) => {
                let s = ident(self.kernel.scalars[n].0);
                quote!(#s)
            }
            Operand::Const(v) => float(v),
        }
    }

    fn op(&self, op: Op) -> TokenStream {
        let math = &self.math;
        match op {
            Op::Unary(UnaryOp::Neg, a) => {
                let a = self.operand(a);
                quote!(-#a)
            }
            Op::Unary(f, a) => {
                let a = self.operand(a);
                let f = ident(f.name());
                quote!(#math::#f(#a))
            }
            Op::Binary(op, a, b) => {
                let (a, b) = (self.operand(a), self.operand(b));
                match op {
                    BinaryOp::Add => quote!(#a + #b),
                    BinaryOp::Sub => quote!(#a - #b),
                    BinaryOp::Mul => quote!(#a * #b),
                    BinaryOp::Div => quote!(#a / #b),
                    BinaryOp::Atan2 => quote!(#math::atan2(#a, #b)),
                }
            }
            Op::Pow(a, e) => {
                let a = self.operand(a);
                let e = float(e);
                quote!(#math::pow(#a, #e))
            }
        }
    }

    fn function(&self, lowered: &LoweredKernel) -> TokenStream {
        let kernel = self.kernel;
        let name = ident(kernel.name);
        let doc = format!(" {}", kernel.doc);
        let mut params: Vec<TokenStream> = Vec::new();
        for (a, arg) in kernel.args.iter().enumerate() {
            let n = if lowered.uses_arg[a] {
                ident(arg.name)
            } else {
                format_ident!("_{}", arg.name)
            };
            let size = arg_size(kernel.name, arg.name);
            params.push(quote!(#n: &[f64; #size]));
        }
        for (s, (scalar, _)) in kernel.scalars.iter().enumerate() {
            let n = if lowered.uses_scalar[s] {
                ident(scalar)
            } else {
                format_ident!("_{}", scalar)
            };
            params.push(quote!(#n: f64));
        }
        // A scalar result computed by the last assignment is returned as that expression.
        let last = lowered.assignments.len().checked_sub(1);
        let tail = match (&kernel.output, lowered.outputs.first()) {
            (KernelOutput::Scalar(_), Some(&Operand::Temp(t))) if Some(t) == last => Some(t),
            _ => None,
        };
        let pairs = sin_cos_pairs(&lowered.assignments, tail);
        let math = &self.math;
        let body = lowered
            .assignments
            .iter()
            .enumerate()
            .filter(|&(i, _)| Some(i) != tail)
            .filter_map(|(i, &op)| match pairs[i] {
                Pairing::Alone => {
                    let t = format_ident!("t{}", i);
                    let rhs = self.op(op);
                    Some(quote!(let #t = #rhs;))
                }
                Pairing::First { sin, cos, arg } => {
                    let (s, c) = (format_ident!("t{}", sin), format_ident!("t{}", cos));
                    let a = self.operand(arg);
                    Some(quote!(let (#s, #c) = #math::sin_cos(#a);))
                }
                Pairing::Second => None,
            });
        match &kernel.output {
            KernelOutput::Scalar(_) => {
                let result = match (tail, lowered.outputs.first()) {
                    (Some(t), _) => self.op(lowered.assignments[t]),
                    (None, Some(&o)) => self.operand(o),
                    (None, None) => float(0.0),
                };
                quote! {
                    #[doc = #doc]
                    #[inline]
                    pub fn #name(#(#params),*) -> f64 {
                        #(#body)*
                        #result
                    }
                }
            }
            KernelOutput::Dense(_) | KernelOutput::Sparse(_) => {
                let size = output_size(kernel);
                let out = if lowered.outputs.is_empty() {
                    ident("_out")
                } else {
                    ident("out")
                };
                let writes = lowered.outputs.iter().enumerate().map(|(j, &o)| {
                    let j = Literal::usize_unsuffixed(j);
                    let v = self.operand(o);
                    quote!(#out[#j] = #v;)
                });
                quote! {
                    #[doc = #doc]
                    #[inline]
                    pub fn #name(#(#params,)* #out: &mut [f64; #size]) {
                        #(#body)*
                        #(#writes)*
                    }
                }
            }
        }
    }
}

/// How an assignment takes part in the fusion of `sin(a)` and `cos(a)` into one `sin_cos(a)`.
#[derive(Clone, Copy)]
enum Pairing {
    /// Emitted on its own.
    Alone,
    /// The earlier of a `sin`/`cos` pair on the same operand: emits both temporaries.
    First {
        sin: usize,
        cos: usize,
        arg: Operand,
    },
    /// The later of a pair: already bound by its partner.
    Second,
}

/// Finds the `sin(a)` / `cos(a)` pairs of a kernel (one argument reduction instead of two);
/// the returned tail assignment, if any, is left alone.
fn sin_cos_pairs(assignments: &[Op], tail: Option<usize>) -> Vec<Pairing> {
    let mut pairs = vec![Pairing::Alone; assignments.len()];
    let mut sines: Vec<(Operand, usize)> = Vec::new();
    let mut cosines: Vec<(Operand, usize)> = Vec::new();
    for (i, op) in assignments.iter().enumerate() {
        if Some(i) == tail {
            continue;
        }
        match *op {
            Op::Unary(UnaryOp::Sin, a) => sines.push((a, i)),
            Op::Unary(UnaryOp::Cos, a) => cosines.push((a, i)),
            _ => {}
        }
    }
    for &(arg, sin) in &sines {
        if let Some(&(_, cos)) = cosines.iter().find(|(b, _)| *b == arg) {
            pairs[sin.min(cos)] = Pairing::First { sin, cos, arg };
            pairs[sin.max(cos)] = Pairing::Second;
        }
    }
    pairs
}

/// The `OcpProblem` impl: slice-taking wrappers that check lengths and call the kernels.
fn trait_impl(ocp: &Ocp, type_name: &Ident, runtime: &TokenStream) -> TokenStream {
    let methods = ocp.kernels().iter().map(|k| {
        let name = ident(k.name);
        let mut params = Vec::new();
        let mut args = Vec::new();
        for arg in &k.args {
            let n = ident(arg.name);
            let label = Literal::string(arg.name);
            params.push(quote!(#n: &[f64]));
            args.push(quote!(#runtime::as_array(#n, #label)?));
        }
        for (scalar, _) in &k.scalars {
            let n = ident(scalar);
            params.push(quote!(#n: f64));
            args.push(quote!(#n));
        }
        match k.output {
            KernelOutput::Scalar(_) => quote! {
                fn #name(#(#params),*) -> Result<f64, #runtime::KernelError> {
                    Ok(#name(#(#args),*))
                }
            },
            _ => quote! {
                fn #name(#(#params,)* out: &mut [f64]) -> Result<(), #runtime::KernelError> {
                    #name(#(#args,)* #runtime::as_array_mut(out, "out")?);
                    Ok(())
                }
            },
        }
    });
    let name = Literal::string(ocp.name());
    let mut tables = Vec::new();
    for k in ocp.kernels() {
        let Some(prefix) = k.pattern_name else {
            continue;
        };
        let rows = format_ident!("{}_ROWS", prefix);
        tables.push(quote!(const #rows: &'static [u16] = &#rows;));
        if !prefix.starts_with("GRAD") {
            let cols = format_ident!("{}_COLS", prefix);
            tables.push(quote!(const #cols: &'static [u16] = &#cols;));
        }
    }
    quote! {
        impl #runtime::OcpProblem for #type_name {
            const NAME: &'static str = #name;
            const NX: usize = NX;
            const NU: usize = NU;
            const NS: usize = NS;
            const NP: usize = NP;
            const N: usize = N;
            const DT: f64 = DT;
            const NG: usize = NG;
            const NG_TERMINAL: usize = NG_TERMINAL;
            const STATE_NAMES: &'static [&'static str] = &STATE_NAMES;
            const INPUT_NAMES: &'static [&'static str] = &INPUT_NAMES;
            const PARAMETER_NAMES: &'static [&'static str] = &PARAMETER_NAMES;
            const STAGE_CONSTRAINT_NAMES: &'static [&'static str] = &STAGE_CONSTRAINT_NAMES;
            const TERMINAL_CONSTRAINT_NAMES: &'static [&'static str] = &TERMINAL_CONSTRAINT_NAMES;
            const X_LB: &'static [f64] = &X_LB;
            const X_UB: &'static [f64] = &X_UB;
            const U_LB: &'static [f64] = &U_LB;
            const U_UB: &'static [f64] = &U_UB;
            const G_LB: &'static [f64] = &G_LB;
            const G_UB: &'static [f64] = &G_UB;
            const G_TERMINAL_LB: &'static [f64] = &G_TERMINAL_LB;
            const G_TERMINAL_UB: &'static [f64] = &G_TERMINAL_UB;
            #(#tables)*
            #(#methods)*
        }
    }
}

/// CamelCase type name for a problem name (`dock_n20` becomes `DockN20`).
pub fn type_name(problem: &str) -> String {
    problem
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|s| !s.is_empty())
        .map(|s| {
            let mut chars = s.chars();
            chars.next().map_or_else(String::new, |c| {
                c.to_ascii_uppercase().to_string() + chars.as_str()
            })
        })
        .collect()
}

/// Emits the whole module for `ocp` (without the header comment).
pub fn emit(ocp: &Ocp, config: &Config) -> Result<TokenStream, CodegenError> {
    let g = ocp.graph();
    let symbol_names =
        |ids: &[ocp_dsl::SymbolId]| strings(ids.iter().map(|s| g.symbol(*s).name.clone()));
    let nx = Literal::usize_unsuffixed(ocp.states().len());
    let nu = Literal::usize_unsuffixed(ocp.inputs().len());
    let ns = Literal::usize_unsuffixed(ocp.n_slacks());
    let np = Literal::usize_unsuffixed(ocp.parameters().len());
    let n = Literal::usize_unsuffixed(ocp.horizon());
    let ng = Literal::usize_unsuffixed(ocp.constraints().len());
    let ngt = Literal::usize_unsuffixed(ocp.terminal_constraints().len());
    let dt = float(ocp.dt());
    let name = Literal::string(ocp.name());
    let state_names = symbol_names(ocp.states());
    let input_names = symbol_names(ocp.inputs());
    let parameter_names = symbol_names(ocp.parameters());
    let constraint_names = strings(ocp.constraints().iter().map(|c| c.name.clone()));
    let terminal_names = strings(ocp.terminal_constraints().iter().map(|c| c.name.clone()));
    let x_lb = floats(ocp.state_bounds().iter().map(|b| b.lb));
    let x_ub = floats(ocp.state_bounds().iter().map(|b| b.ub));
    let u_lb = floats(ocp.input_bounds().iter().map(|b| b.lb));
    let u_ub = floats(ocp.input_bounds().iter().map(|b| b.ub));
    let g_lb = floats(ocp.constraints().iter().map(|c| c.bounds.lb));
    let g_ub = floats(ocp.constraints().iter().map(|c| c.bounds.ub));
    let gt_lb = floats(ocp.terminal_constraints().iter().map(|c| c.bounds.lb));
    let gt_ub = floats(ocp.terminal_constraints().iter().map(|c| c.bounds.ub));

    let math = path(&config.math_path);
    let mut sparsity = Vec::new();
    let mut functions = Vec::new();
    for kernel in ocp.kernels() {
        if let (Some(prefix), Some(pattern)) = (kernel.pattern_name, kernel.output.pattern()) {
            let nnz_name = format_ident!("NNZ_{}", prefix);
            let rows_name = format_ident!("{}_ROWS", prefix);
            let nnz = Literal::usize_unsuffixed(pattern.nnz());
            let rows = indices(pattern.entries.iter().map(|e| e.0))?;
            let doc = format!(
                " Number of structural non-zeros written by [`{}`].",
                kernel.name
            );
            sparsity.push(quote! {
                #[doc = #doc]
                pub const #nnz_name: usize = #nnz;
                #[doc = " Row of each non-zero."]
                pub const #rows_name: [u16; #nnz_name] = #rows;
            });
            if !prefix.starts_with("GRAD") {
                let cols_name = format_ident!("{}_COLS", prefix);
                let cols = indices(pattern.entries.iter().map(|e| e.1))?;
                sparsity.push(quote! {
                    #[doc = " Column of each non-zero."]
                    pub const #cols_name: [u16; #nnz_name] = #cols;
                });
            }
        }
        if kernel.name == "stage_linearization" {
            let len = Literal::usize_unsuffixed(kernel.output_len());
            sparsity.push(quote! {
                #[doc = " Number of values written by [`stage_linearization`]."]
                pub const STAGE_LINEARIZATION_LEN: usize = #len;
            });
        }
        if kernel.name == "stage_values" {
            let len = Literal::usize_unsuffixed(kernel.output_len());
            sparsity.push(quote! {
                #[doc = " Number of values written by [`stage_values`]."]
                pub const STAGE_VALUES_LEN: usize = #len;
            });
        }
        let lowered = lower(&g, kernel)?;
        functions.push(
            Emitter {
                kernel,
                math: math.clone(),
            }
            .function(&lowered),
        );
    }
    let type_ident = ident(
        &config
            .type_name
            .clone()
            .unwrap_or_else(|| type_name(ocp.name())),
    );
    let type_doc = format!(" The problem \"{}\" as a type for the solver.", ocp.name());
    let problem_type = match &config.runtime_path {
        Some(runtime) => {
            let imp = trait_impl(ocp, &type_ident, &path(runtime));
            let runtime = path(runtime);
            quote! {
                #[doc = #type_doc]
                #[derive(Clone, Copy, Debug, Default)]
                pub struct #type_ident;
                #imp
                #[doc = " The SQP solver of this problem, with its sizes filled in."]
                pub type Solver = #runtime::sqp::Sqp<#type_ident, N, NX, NU, NG, NG_TERMINAL>;
            }
        }
        None => quote!(),
    };
    Ok(quote! {
        #[doc = " Problem name."]
        pub const NAME: &str = #name;
        #[doc = " Number of states."]
        pub const NX: usize = #nx;
        #[doc = " Number of stage inputs: controls, then slacks."]
        pub const NU: usize = #nu;
        #[doc = " Number of slacks (the last stage inputs)."]
        pub const NS: usize = #ns;
        #[doc = " Number of parameters."]
        pub const NP: usize = #np;
        #[doc = " Number of stages."]
        pub const N: usize = #n;
        #[doc = " Number of stage constraints."]
        pub const NG: usize = #ng;
        #[doc = " Number of terminal constraints."]
        pub const NG_TERMINAL: usize = #ngt;
        #[doc = " Sampling time in seconds."]
        pub const DT: f64 = #dt;
        #[doc = " State names."]
        pub const STATE_NAMES: [&str; NX] = #state_names;
        #[doc = " Stage input names."]
        pub const INPUT_NAMES: [&str; NU] = #input_names;
        #[doc = " Parameter names."]
        pub const PARAMETER_NAMES: [&str; NP] = #parameter_names;
        #[doc = " Stage constraint names."]
        pub const STAGE_CONSTRAINT_NAMES: [&str; NG] = #constraint_names;
        #[doc = " Terminal constraint names."]
        pub const TERMINAL_CONSTRAINT_NAMES: [&str; NG_TERMINAL] = #terminal_names;
        #[doc = " Lower state bounds (stages 1..=N)."]
        pub const X_LB: [f64; NX] = #x_lb;
        #[doc = " Upper state bounds (stages 1..=N)."]
        pub const X_UB: [f64; NX] = #x_ub;
        #[doc = " Lower input bounds."]
        pub const U_LB: [f64; NU] = #u_lb;
        #[doc = " Upper input bounds."]
        pub const U_UB: [f64; NU] = #u_ub;
        #[doc = " Lower stage-constraint bounds."]
        pub const G_LB: [f64; NG] = #g_lb;
        #[doc = " Upper stage-constraint bounds."]
        pub const G_UB: [f64; NG] = #g_ub;
        #[doc = " Lower terminal-constraint bounds."]
        pub const G_TERMINAL_LB: [f64; NG_TERMINAL] = #gt_lb;
        #[doc = " Upper terminal-constraint bounds."]
        pub const G_TERMINAL_UB: [f64; NG_TERMINAL] = #gt_ub;
        #(#sparsity)*
        #(#functions)*
        #problem_type
    })
}
