"""The HTTP API's routers, one module per resource: :mod:`.reach`, :mod:`.trials`,
:mod:`.control`, :mod:`.scene`. Each ``build(guards)`` registers its module-level
endpoints with the token guards this configuration needs (:class:`service.deps.Guards`)."""
