"""The science of relight: each module one piece of the method of Grosch, Mueller and
Kresse (2003); ``stages.steps`` declares the DAG stages that call them."""

from stages import steps  # noqa: F401
