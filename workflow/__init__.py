"""The human-in-the-loop workflow: the services every face (the live server, the dashboard, the
CLI) calls. Supervision phases and their transition table (:mod:`workflow.control`), recording
and collection, training from the database, the online rounds (Algorithm 1), evaluations,
review and relabelling, exports, videos of recorded episodes, and the live session's published
snapshot. Below the faces, above ``trainer``, ``storage`` and ``sim``."""
