"""The report layer of ``safeplatoon reproduce``, between ``commands`` and ``evaluation``: one
:class:`~.section.Section` per report section (its jobs, its claims over typed results, its
rendering and files), the job runner (:mod:`.runner`: in process or on Ray), the number and
markdown formatting (:mod:`.fmt`), the file writing (:mod:`.files`) and the loop over the
sections (:mod:`.reproduction`)."""
