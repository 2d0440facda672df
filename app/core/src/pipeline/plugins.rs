//! The solver and fitters a run asked for, as plugins where they were found
//! (the built-in ones stand in when their plugin is missing).

use super::*;

/// The solver and fitters asked for, as plugins where they were found.
pub(super) struct Plugins<'h> {
    pub(super) solver_id: String,
    pub(super) solver: Option<&'h LoadedPlugin>,
    /// The built-in solver of that id, standing in for a missing plugin.
    pub(super) builtin: SolverId,
    pub(super) ptm: Option<&'h LoadedPlugin>,
    pub(super) hsh: Option<&'h LoadedPlugin>,
}

impl<'h> Plugins<'h> {
    /// Looks up the solver (refusing an id neither a plugin nor built in)
    /// and the PTM and HSH fitters.
    pub(super) fn find(opts: &Options, host: &'h PluginHost) -> Result<Self, Error> {
        let solver_id = opts.process.solver.id().to_owned();
        let solver = host.find(Kind::Solver, &solver_id);
        let builtin = SolverId::from_id(&solver_id);
        if solver.is_none() && builtin.is_none() {
            return Err(unknown_solver(host, &solver_id));
        }
        Ok(Self {
            solver,
            builtin: builtin.unwrap_or(SolverId::Robust),
            ptm: host.find(Kind::PtmFitter, "ptm"),
            hsh: host.find(Kind::PtmFitter, "hsh"),
            solver_id,
        })
    }

    pub(super) fn ps_options(&self, opts: &Options) -> PsOptions {
        let mut options = PsOptions {
            solver: self.builtin,
            ..PsOptions::default()
        };
        if opts.process.precise {
            options.robust.convergence_rad = ps::RobustOptions::PRECISE_CONVERGENCE_RAD;
        }
        options
    }

    /// The solver plugin, or the built-in solver with a warning naming
    /// where the plugin was looked for.
    pub(super) fn choice(
        &self,
        host: &PluginHost,
        warnings: &mut Vec<String>,
    ) -> solve::SolverChoice<'h> {
        match self.solver {
            Some(p) => solve::SolverChoice::Plugin(p),
            None => {
                warnings.push(format!(
                    "solver plugin {} was not found (searched {}); the built-in solver was used",
                    self.solver_id,
                    host.searched
                        .iter()
                        .map(|(d, _)| d.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
                solve::SolverChoice::Builtin
            }
        }
    }

    /// The PTM and HSH fits asked for, by plugin or built in.
    pub(super) fn fit_request<'a>(
        &self,
        opts: &Options,
        display: Option<&'a DisplayEncoder>,
        warnings: &mut Vec<String>,
    ) -> solve::FitRequest<'a>
    where
        'h: 'a,
    {
        if opts.process.ptm.is_some() && self.ptm.is_none() {
            warnings.push(
                "the PTM fitter plugin was not found; the built-in fitter was used".to_owned(),
            );
        }
        if opts.process.rti && self.hsh.is_none() {
            warnings.push(
                "the HSH fitter plugin was not found; the built-in fitter was used".to_owned(),
            );
        }
        solve::FitRequest {
            ptm: opts.process.ptm.map(|p| (p.format(), self.ptm)),
            hsh: opts.process.rti.then_some(self.hsh),
            display,
        }
    }

    /// Near lights and demosaiced RAW frames are the built-in solver's:
    /// says so when a solver plugin was asked for.
    pub(super) fn warn_built_in_takes_over(
        &self,
        pass: &solve::Pass<'_>,
        near: Option<&(NearGeometry, String)>,
        warnings: &mut Vec<String>,
    ) {
        let solver_id = &self.solver_id;
        if let (Some((_, from)), solve::SolverChoice::Plugin(p)) = (near, &pass.solver) {
            warnings.push(format!(
                "near lights ({from}) are solved by the built-in {solver_id} solver; the solver plugin {} takes distant lights only",
                p.path.display()
            ));
        } else if let (Some(_), solve::SolverChoice::Plugin(p)) = (&pass.cfa, &pass.solver) {
            warnings.push(format!(
                "demosaiced RAW frames are solved by the built-in {solver_id} solver, from each pixel's own photosite; the solver plugin {} takes full RGB only",
                p.path.display()
            ));
        }
    }
}

pub(super) fn unknown_solver(host: &wedgelight_plugin_api::PluginHost, solver_id: &str) -> Error {
    let refused: Vec<String> = host
        .refused
        .iter()
        .map(|r| format!("{} ({})", r.path.display(), r.reason))
        .collect();
    let mut ids = crate::plugins::solver_ids(host);
    for b in wedgelight_plugin_api::BUILTIN_SOLVERS {
        if !ids.contains(&b) {
            ids.push(b);
        }
    }
    Error::options(format!(
        "solver {solver_id:?} is not known; the solvers are {}{}",
        ids.join(", "),
        if refused.is_empty() {
            String::new()
        } else {
            format!("; plugins refused: {}", refused.join("; "))
        }
    ))
}
