//! Test plugin: a solver that panics and one that returns an error.

use wedgelight_plugin_api::{
    export_plugins, Context, PluginError, SolveBuffers, SolveRequest, Solver,
};

struct Panics;

impl Solver for Panics {
    fn solve(
        &self,
        req: &SolveRequest<'_>,
        _: &Context<'_>,
        _: &mut SolveBuffers<'_>,
    ) -> Result<String, PluginError> {
        let lights = req.stack.lights;
        panic!("deliberately, with {lights} lights");
    }
}

struct Fails;

impl Solver for Fails {
    fn solve(
        &self,
        _: &SolveRequest<'_>,
        _: &Context<'_>,
        _: &mut SolveBuffers<'_>,
    ) -> Result<String, PluginError> {
        Err(PluginError::failed("this solver always fails"))
    }
}

export_plugins! {
    solver "test-panics", "panics in solve" => Panics,
    solver "test-fails", "returns an error" => Fails,
}
