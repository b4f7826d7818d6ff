"""Runs inside dynamax's own environment (numpy, jax, dynamax only; never filterkit).

    python dynamax_worker.py spec.json data.npz out.json out.npz

``spec.json`` names the model (``linear``: F, H as matrices; ``pendulum``: the benchmark's damped
pendulum with a torque input, written in jax like ``speed/systems.py``'s numpy model) and the
jobs: a filter (``lgssm``, ``ekf``, ``ukf``) over the whole batch (``jit(vmap(...))``) or over
the first system only (``jit(...)``). ``data.npz`` holds Q, R, (F, H,) the observations z
[B, T, obs], the inputs u [B, T, 1] (pendulum) and, per filter, the distribution of x_0 before its
first update (``m1.<filter>``, ``P1.<filter>``; shared [D] or per system [B, D]). Each job is
called once (compile and run, reported apart), then timed; its filtered moments on the first
``subset`` systems are written to ``out.npz``, with an untimed rerun without dynamax's
``psd_solve`` boost (1e-9 I added to every innovation covariance) beside them.

    python dynamax_worker.py --serve spec.json data.npz

serves single timed calls for an interleaved comparison (``benchmarks/paired_speed.py``): it
prints ``ready`` once the spec's jobs are compiled, then answers each line ``<job> warm`` or
``<job> cold <i>`` (the i-th new parameter values, as jit arguments) on stdin with the seconds
of that one call and the minor page faults the process took during it, until stdin closes.
"""

import functools
import json
import resource
import sys
import time

import numpy as np


def setup(spec_path, data_path):
    """(compiled, new_parameters, job_args, d): the jobs' compiled functions of :func:`main`."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from dynamax.linear_gaussian_ssm import (
        ParamsLGSSM,
        ParamsLGSSMDynamics,
        ParamsLGSSMEmissions,
        ParamsLGSSMInitial,
        lgssm_filter,
    )
    from dynamax.nonlinear_gaussian_ssm import (
        ParamsNLGSSM,
        UKFHyperParams,
        extended_kalman_filter,
        unscented_kalman_filter,
    )

    spec = json.load(open(spec_path))
    d = {key: np.asarray(value) for key, value in np.load(data_path).items()}
    model = spec["model"]
    Q, R = jnp.asarray(d["Q"]), jnp.asarray(d["R"])
    with_inputs = model["kind"] == "pendulum"
    base_damping = model.get("damping", 0.0)
    if with_inputs:
        dt, length, gravity = model["dt"], model["length"], model["gravity"]

        def model_functions(damping):
            def f(x, u):  # semi-implicit Euler, as the numpy model
                accel = -(gravity / length) * jnp.sin(x[0]) - damping * x[1] + u[0] / length**2
                velocity = x[1] + dt * accel
                return jnp.stack([x[0] + dt * velocity, velocity])

            def h(x, u):
                return x[:1]

            return f, h
    else:
        F, H = jnp.asarray(d["F"]), jnp.asarray(d["H"])

        def model_functions(damping):
            def f(x):
                return F @ x

            def h(x):
                return H @ x

            return f, h

    hyper = UKFHyperParams(**spec["ukf"])
    fields = ["filtered_means", "filtered_covariances"]

    def one_system(kind):
        """filter(m1, P1, z, u, Q, R, damping) for one system: dynamax's own function, its
        parameters built inside (from arguments or, closed over, constants)."""

        def run(m1, P1, z, u, Q, R, damping):
            if kind == "lgssm":
                params = ParamsLGSSM(
                    initial=ParamsLGSSMInitial(mean=m1, cov=P1),
                    dynamics=ParamsLGSSMDynamics(weights=F, bias=None, input_weights=None, cov=Q),
                    emissions=ParamsLGSSMEmissions(weights=H, bias=None, input_weights=None, cov=R),
                )
                return lgssm_filter(params, z)
            f, h = model_functions(damping)
            params = ParamsNLGSSM(m1, P1, f, Q, h, R)
            inputs = u if with_inputs else None
            if kind == "ekf":
                return extended_kalman_filter(params, z, inputs=inputs, output_fields=fields)
            return unscented_kalman_filter(params, z, hyper, inputs=inputs, output_fields=fields)

        return run

    def compiled(kind, batched, shared_prior, *, parametric=False):
        """jit(vmap(...)) or jit(...); ``parametric``: Q, R and the damping are jit arguments
        (new values recompile nothing), else constants closed over."""
        run = one_system(kind)
        if not parametric:
            constant = run

            def run(m1, P1, z, u):
                return constant(m1, P1, z, u, Q, R, base_damping)

        extra = (None, None, None) if parametric else ()
        if not batched:
            return jax.jit(run)
        prior_axis = None if shared_prior else 0
        return jax.jit(
            jax.vmap(run, in_axes=(prior_axis, prior_axis, 0, 0 if with_inputs else None, *extra))
        )

    def new_parameters(i):
        """The i-th call's parameters (i = 0: the run's own): a new process noise level and,
        on the pendulum, a new damping, as filterkit's cold rows."""
        scale = (1.0 + 0.01 * i) ** 2 if not with_inputs else 1.0
        return (
            jax.device_put(Q * scale),
            jax.device_put(R),
            jnp.asarray(base_damping + (0.001 * i if with_inputs else 0.0)),
        )

    z = jnp.asarray(d["z"])
    u = jnp.asarray(d["u"]) if with_inputs else None

    def job_args(kind, batched):
        """(m1, P1, z, u) of a job over the whole batch, or of the first system only."""
        m1, P1 = jnp.asarray(d[f"m1.{kind}"]), jnp.asarray(d[f"P1.{kind}"])
        if batched:
            return m1, P1, z, u
        shared = m1.ndim == 1
        return (
            m1 if shared else m1[0],
            P1 if shared else P1[0],
            z[0],
            None if u is None else u[0],
        )

    return compiled, new_parameters, job_args, d


def timed(fn, args):
    """(seconds, result) of one call, the result ready."""
    import jax

    start = time.perf_counter()
    post = jax.block_until_ready(fn(*args))
    return time.perf_counter() - start, post


def main(spec_path, data_path, out_json, out_npz):
    import dynamax
    import dynamax.linear_gaussian_ssm.inference as lgssm_inference
    import dynamax.nonlinear_gaussian_ssm.inference_ekf as ekf_inference
    import dynamax.nonlinear_gaussian_ssm.inference_ukf as ukf_inference
    import jax

    spec = json.load(open(spec_path))
    compiled, new_parameters, job_args, d = setup(spec_path, data_path)

    def cold_job(kind, batched, shared_prior, data, subset):
        """New parameter values at every call, passed as jit arguments (made before each timed
        call); the last call, untimed, with the run's own parameters (for the agreement)."""
        fn = compiled(kind, batched, shared_prior, parametric=True)
        first_s, _ = timed(fn, (*data, *new_parameters(1)))
        runs = []
        while len(runs) < spec["max_repeats"]:
            parameters = jax.block_until_ready(new_parameters(len(runs) + 2))
            runs.append(timed(fn, (*data, *parameters))[0])
            if len(runs) >= spec["repeats"] and sum(runs) >= spec["min_total_s"]:
                break
        post = fn(*data, *new_parameters(0))
        return {
            "first_call_s": first_s,
            "runs_s": runs,
            "best_s": min(runs),
            "median_s": float(np.median(runs)),
            "post": post,
        }

    out_arrays, jobs = {}, {}
    for job in spec["jobs"]:
        kind, batched, name = job["filter"], job["batched"], job["name"]
        shared_prior = np.ndim(d[f"m1.{kind}"]) == 1
        args = job_args(kind, batched)
        m1, P1, z, u = job_args(kind, True)
        fn = compiled(kind, batched, shared_prior)
        first_s, post = timed(fn, args)
        runs = []
        while len(runs) < spec["max_repeats"]:
            runs.append(timed(fn, args)[0])
            if len(runs) >= spec["repeats"] and sum(runs) >= spec["min_total_s"]:
                break
        subset = job["subset"] if batched else 1
        means, covs = post.filtered_means, post.filtered_covariances
        if not batched:
            means, covs = means[None], covs[None]
        out_arrays[f"{name}.means"] = np.asarray(means[:subset])
        out_arrays[f"{name}.covs"] = np.asarray(covs[:subset])
        # dynamax regularises every innovation covariance (psd_solve adds 1e-9 I); an untimed
        # rerun without that boost shows whether it accounts for the difference to filterpy.
        modules = (lgssm_inference, ekf_inference, ukf_inference)
        boosted = [module.psd_solve for module in modules]
        for module, original in zip(modules, boosted):
            module.psd_solve = functools.partial(original, diagonal_boost=0.0)
        try:
            exact_args = args
            if batched:
                exact_args = (
                    m1 if shared_prior else m1[:subset],
                    P1 if shared_prior else P1[:subset],
                    z[:subset],
                    None if u is None else u[:subset],
                )
            exact = compiled(kind, batched, shared_prior)(*exact_args)
        finally:
            for module, original in zip(modules, boosted):
                module.psd_solve = original
        exact_means, exact_covs = exact.filtered_means, exact.filtered_covariances
        if not batched:
            exact_means, exact_covs = exact_means[None], exact_covs[None]
        out_arrays[f"{name}.exact_means"] = np.asarray(exact_means)
        out_arrays[f"{name}.exact_covs"] = np.asarray(exact_covs)
        jobs[name] = {
            "filter": kind,
            "batched": batched,
            "first_call_s": first_s,
            "runs_s": runs,
            "best_s": min(runs),
            "median_s": float(np.median(runs)),
        }
        if job.get("cold"):
            jobs[name]["cold"] = cold_job(kind, batched, shared_prior, args[:4], subset)
            post = jobs[name]["cold"].pop("post")
            means, covs = post.filtered_means, post.filtered_covariances
            if not batched:
                means, covs = means[None], covs[None]
            out_arrays[f"{name}.cold_means"] = np.asarray(means[:subset])
            out_arrays[f"{name}.cold_covs"] = np.asarray(covs[:subset])
    np.savez(out_npz, **out_arrays)
    versions = {
        "jax": jax.__version__,
        "jaxlib": getattr(__import__("jaxlib"), "__version__", None),
        "dynamax": getattr(dynamax, "__version__", None),
        "numpy": np.__version__,
    }
    devices = [str(x) for x in jax.devices()]
    json.dump({"jobs": jobs, "versions": versions, "devices": devices}, open(out_json, "w"))


def serve(spec_path, data_path):
    """Answer single timed calls on stdin (see the module docs)."""
    spec = json.load(open(spec_path))
    compiled, new_parameters, job_args, d = setup(spec_path, data_path)
    calls = {}
    for job in spec["jobs"]:
        kind, batched = job["filter"], job["batched"]
        args = job_args(kind, batched)
        shared = np.ndim(d[f"m1.{kind}"]) == 1
        warm, cold = (
            compiled(kind, batched, shared),
            compiled(kind, batched, shared, parametric=True),
        )
        timed(warm, args)  # compile both before the first timed call
        timed(cold, (*args, *new_parameters(1)))
        calls[job["name"]] = (warm, cold, args)
    print("ready", flush=True)
    for line in sys.stdin:
        name, mode, *index = line.split()
        warm, cold, args = calls[name]
        if mode == "warm":
            fn = warm
        else:
            import jax

            fn, args = cold, (*args, *jax.block_until_ready(new_parameters(int(index[0]))))
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        seconds = timed(fn, args)[0]
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        print(repr(seconds), faults, flush=True)


if __name__ == "__main__":
    if sys.argv[1] == "--serve":
        serve(*sys.argv[2:4])
    else:
        main(*sys.argv[1:5])
