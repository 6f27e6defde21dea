"""Pure helpers of the distributed runtime (``services/agent|fusion|sim|mission``): the runtime settings,
the episodes the services agree on, and the map / frontier conversions between the policy and the bus."""
