"""The kinds of job the studio can run: each is a function a worker imports by its dotted path.

A job function is ``fn(ctx: JobContext, **params) -> dict`` (``studio.worker.JobContext``): it reports
progress and metrics through ``ctx``, saves its own resumable state under ``ctx.job_dir`` (and reads it
back when ``ctx.resume``), registers the checkpoint it produces, and returns a small JSON result.
Adding a kind is one entry here with a pydantic model of its parameters.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError


class JobKindError(ValueError):
    """Unknown job kind or invalid parameters; the message says which."""


def integral(value):
    return int(value) if isinstance(value, float) and value.is_integer() else value


# A JSON integer: 3 or 3.0 (JSON Schema counts both), never true or "3" (the models are strict).
Int = Annotated[int, BeforeValidator(integral)]
Seed = Annotated[Int, Field(ge=0, le=2**31 - 1, description="random seed")]


class _Params(BaseModel):
    # Strict: a string is not read as a list of clips, nor false as a number.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class ImitationParams(_Params):
    clips: list[str] = Field(min_length=1, max_length=64, description="clip names to learn from")
    steps: Int = Field(200, ge=1, le=100_000, description="gradient steps")
    batch: Int = Field(64, ge=4, le=1024, description="reference states per step")
    learning_rate: float = Field(1e-3, gt=0.0, le=0.1)
    hidden: Int = Field(128, ge=8, le=1024)
    save_every: Int = Field(20, ge=1, le=10_000, description="steps between resumable checkpoints")
    seed: Seed = 0


class ProxyParams(_Params):
    clips: list[str] = Field(min_length=1, max_length=64)
    iterations: Int = Field(10, ge=1, le=100_000, description="PPO iterations")
    num_envs: Int = Field(32, ge=2, le=1024)
    seed: Seed = 0


class ResidualParams(_Params):
    clips: list[str] = Field(min_length=1, max_length=16, description="the new behaviour's clips")
    bfm_checkpoint: str | None = Field(None, max_length=500, description="the frozen BFM, an id of GET "
                                       "/api/checkpoints (default: the session's, or the newest)")
    iterations: Int = Field(10, ge=1, le=100_000, description="PPO iterations")
    num_envs: Int = Field(32, ge=2, le=1024)
    seed: Seed = 0


class TsneParams(_Params):
    clips: list[str] = Field(min_length=1, max_length=16)
    checkpoint_kind: str | None = Field(None, description="a latent model's kind (bfm) or null: goal space")
    checkpoint_path: str | None = Field(None, max_length=500, description="a BFM: an id of GET /api/checkpoints")
    seconds: float = Field(4.0, gt=0.0, le=30.0, description="seconds of each clip to sample")
    stride: Int = Field(2, ge=1, le=50, description="control steps between samples")
    perplexity: float = Field(30.0, gt=1.0, le=100.0)
    seed: Seed = 0


@dataclasses.dataclass(frozen=True)
class JobKind:
    target: str  # "module:function"
    params: type[BaseModel]
    resumable: bool
    description: str


JOB_KINDS: dict[str, JobKind] = {
    "imitation": JobKind(
        "studio.train_jobs:train_imitation", ImitationParams, True,
        "supervised MLP on reference states -> next reference joint targets (a short real training run that "
        "needs no BFM)"),
    "proxy": JobKind(
        "studio.train_jobs:train_proxy", ProxyParams, True,
        "PPO training of the proxy tracking agent on the chosen clips (bfm.proxy)"),
    "tsne": JobKind(
        "studio.latents:tsne_job", TsneParams, False,
        "t-SNE of the BFM's prior latents (or of goals, with no BFM) over reference clips"),
    "residual": JobKind(
        "studio.train_jobs:train_residual", ResidualParams, True,
        "residual fine-tuning (paper V.D): PPO of a residual decoder on the frozen BFM for new clips (bfm.residual)"),
}


def validate_params(kind: str, params: dict) -> dict:
    if kind not in JOB_KINDS:
        raise JobKindError(f"unknown job kind '{kind}'; kinds are {sorted(JOB_KINDS)}")
    try:
        return JOB_KINDS[kind].params.model_validate(params).model_dump()
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'params'}: {e['msg']}" for e in exc.errors())
        raise JobKindError(f"invalid parameters for a '{kind}' job: {problems}") from exc


def describe() -> list[dict]:
    return [{"kind": k, "description": v.description, "resumable": v.resumable,
             "params": v.params.model_json_schema()} for k, v in JOB_KINDS.items()]
