"""bldgctl's service: REST API, database, scheduler and command line, on top of controller."""
