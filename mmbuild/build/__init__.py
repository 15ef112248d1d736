"""The whole build as a sequence of stages: configuration (:mod:`~mmbuild.build.config`),
output and cache layout (:mod:`~mmbuild.build.cache`), the stages
(:mod:`~mmbuild.build.stages`, :mod:`~mmbuild.build.template`) and :func:`build`
(:mod:`~mmbuild.build.pipeline`)."""

from mmbuild.build.config import BuildConfig  # noqa: F401
from mmbuild.build.pipeline import BuildResult, build, reference_layout  # noqa: F401

__all__ = ["BuildConfig", "BuildResult", "build", "reference_layout"]
