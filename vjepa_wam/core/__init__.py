"""The bottom layer every folder of the library reads: batch keys (constants), file writes (io), settings checks
(settings), the registry type (registry) and checkpoint reads (checkpoint_file)."""
