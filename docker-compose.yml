# The service is added by issue 4; this file is filled then.
services: {}
