"""bucketfill.client"""
