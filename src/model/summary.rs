//! `ccl model summary`: the parameter tensors of a module, by path, and their total.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;

#[derive(Default)]
struct Collector {
    path: Vec<String>,
    rows: Vec<(String, Vec<usize>)>,
}

impl ModuleVisitor for Collector {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let path = self
            .path
            .iter()
            .filter(|p| !p.is_empty())
            .cloned()
            .collect::<Vec<_>>()
            .join(".");
        self.rows.push((path, param.shape().as_slice().to_vec()));
    }
}

/// (path, shape) of every float parameter (BatchNorm running statistics included).
pub fn parameters<M: Module>(module: &M) -> Vec<(String, Vec<usize>)> {
    let mut c = Collector::default();
    module.visit(&mut c);
    c.rows
}

/// A plain-text layer table ending in `parameters: N` (trainable parameters, as
/// `Module::num_params` counts them).
pub fn table<M: Module>(module: &M) -> String {
    let rows = parameters(module);
    let width = rows.iter().map(|r| r.0.len()).max().unwrap_or(10).max(9);
    let mut out = format!(
        "{:<width$}  {:>18}  {:>10}\n",
        "parameter", "shape", "count"
    );
    for (path, shape) in &rows {
        let count: usize = shape.iter().product();
        let shape = shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("×");
        out += &format!("{path:<width$}  {shape:>18}  {count:>10}\n");
    }
    out += &format!("parameters: {}\n", module.num_params());
    out
}
