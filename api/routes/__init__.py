"""One router per resource: ``runs`` (the REST API of runs), ``health`` (liveness and service
info), ``dashboard`` (the static page at ``/``)."""
