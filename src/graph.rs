//! The stage graph: cycle detection with a named cycle, and dependency order. It sees stages only
//! as [`StageNode`]s, so it depends on no loader (and the loader on it, not both ways).

use crate::diagnostics::{ConfigError, SourceText};
use petgraph::algo::tarjan_scc;
use petgraph::graph::DiGraph;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// What the graph needs of a stage: its name, where it is declared, and the stages it reads.
pub struct StageNode<'a> {
    pub name: &'a str,
    pub span: std::ops::Range<usize>,
    /// Indices of the stages whose outputs it reads.
    pub inputs: Vec<usize>,
}

/// Returns the stages in dependency order, or an error naming every stage on a cycle.
pub fn check_acyclic(source: &SourceText, stages: &[StageNode]) -> Result<Vec<usize>, ConfigError> {
    match stable_order(stages) {
        Some(order) => Ok(order),
        None => {
            // Only a file with a cycle pays for the graph that names it.
            let mut graph = DiGraph::<usize, ()>::new();
            let nodes: Vec<_> = (0..stages.len()).map(|i| graph.add_node(i)).collect();
            for (index, stage) in stages.iter().enumerate() {
                for &from in &stage.inputs {
                    graph.add_edge(nodes[from], nodes[index], ());
                }
            }
            let cycle = tarjan_scc(&graph)
                .into_iter()
                .find(|scc| scc.len() > 1 || graph.contains_edge(scc[0], scc[0]))
                .expect("toposort failed, so some strongly connected component is a cycle");
            let mut members: Vec<usize> = cycle.into_iter().map(|n| graph[n]).collect();
            members.sort_unstable();
            let names: Vec<String> = members.iter().map(|&i| format!("`{}`", stages[i].name)).collect();
            let mut error = ConfigError::at(
                source,
                stages[members[0]].span.clone(),
                format!("the stages {} form a cycle", names.join(" → ")),
                "on the cycle",
            )
            .help("a stage cannot depend on its own output, directly or through others: remove one of these inputs");
            for &i in &members[1..] {
                error = error.also(stages[i].span.clone(), "on the cycle");
            }
            Err(error)
        }
    }
}

/// Kahn's algorithm taking the earliest-declared ready stage first, so that order (and every
/// listing) follows the file. None if there is a cycle.
fn stable_order(stages: &[StageNode]) -> Option<Vec<usize>> {
    let mut missing_inputs: Vec<usize> = stages.iter().map(|s| s.inputs.len()).collect();
    let mut dependents: Vec<Vec<usize>> = vec![vec![]; stages.len()];
    for (index, stage) in stages.iter().enumerate() {
        for &from in &stage.inputs {
            dependents[from].push(index);
        }
    }
    let mut ready: BinaryHeap<Reverse<usize>> =
        (0..stages.len()).filter(|&i| missing_inputs[i] == 0).map(Reverse).collect();
    let mut order = Vec::with_capacity(stages.len());
    while let Some(Reverse(index)) = ready.pop() {
        order.push(index);
        for &d in &dependents[index] {
            missing_inputs[d] -= 1;
            if missing_inputs[d] == 0 {
                ready.push(Reverse(d));
            }
        }
    }
    (order.len() == stages.len()).then_some(order)
}
